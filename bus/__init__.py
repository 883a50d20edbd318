"""forcerig.bus: the transport -- Zenoh sessions, the wire schema, CAN, clocks, impairments."""
