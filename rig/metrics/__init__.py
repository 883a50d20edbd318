"""A log's metrics: reading an MCAP log into columns and the figures of a run from it."""
