"""Recording: the MCAP log of a run, its Foxglove view (file and live), and the live state file."""
