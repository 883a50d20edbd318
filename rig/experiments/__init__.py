"""The experiments: a run of one row (and its bisection), the demo, a sweep, the paper, a replay."""
