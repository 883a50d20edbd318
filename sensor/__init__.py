"""forcerig.sensor: the wrist F/T sensor, its model and its CAN protocol (the DBC)."""
