"""forcerig.plant: the DART PUMA 560 in contact with its environment, as a process."""
