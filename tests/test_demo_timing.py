"""The demo's timing envelope: a realtime run is a measurement only if its timing held."""

from __future__ import annotations

import numpy as np

from forcerig.rig import scenario
from forcerig.rig.experiments.demo import timing_envelope

RT = scenario.load("scenarios/demo.toml", {"run.clock": "realtime"})
LS = scenario.load("scenarios/demo.toml", {"run.clock": "lockstep"})


def stable_up_to(d_max: int):
    return lambda d: "converged" if d <= d_max else "unstable"


def test_a_run_whose_timing_held_is_a_measurement() -> None:
    delays = np.array([1] * 990 + [2] * 10)
    assert timing_envelope(RT, {"overruns": 1}, 1000, delays, stable_up_to(3)) == ""


def test_overruns_watchdog_and_a_tail_that_changes_the_verdict_are_each_named() -> None:
    delays = np.array([1] * 900 + [6] * 100)
    why = timing_envelope(RT, {"overruns": 5, "watchdog_trips": 2}, 1000, delays,
                          stable_up_to(3))
    assert "5 overruns in 1000 steps" in why
    assert "watchdog held the arm 2 time(s)" in why
    assert "loop delay p99 6 samples" in why and "unstable" in why


def test_a_long_tail_that_does_not_change_the_verdict_is_fine() -> None:
    delays = np.array([1] * 900 + [6] * 100)
    assert timing_envelope(RT, {}, 1000, delays, stable_up_to(10)) == ""


def test_lockstep_runs_have_no_timing_to_meet() -> None:
    assert timing_envelope(LS, {"overruns": 50}, 100, np.array([]), stable_up_to(1)) == ""
