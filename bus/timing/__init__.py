"""Time and the CPU: the injected clocks of the loops (``clock``) and the best scheduling a
process may have (``sched``)."""
