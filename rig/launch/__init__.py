"""Launching: a run's processes (orchestrator) and hosts; the pool and Dask engine of many."""
