"""Judging: the paper's rows, their theory against the measurement, the verdicts and the plots."""
