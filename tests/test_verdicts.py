"""Verdicts that look at what happened: a force that 'converged' while the plant held the
arm (its commands refused, stale or missing) is not the law converging."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forcerig.rig import scenario
from forcerig.rig.experiments.bisect import stability
from forcerig.rig.metrics.analysis import HELD_MAX, Log, force_metrics


def _log(scen: scenario.Scenario, held_from: int | None) -> Log:
    """A steady f_des on the surface for the whole run; the arm held from ``held_from``."""
    n = scen.n_steps + 1
    normal = np.asarray(scen.environment.normal, dtype=float)
    f_W = (scen.controller.f_des * normal).tolist()  # the arm pushes along -normal
    truths = [{"t": k * scen.run.dt, "f_contact_W": f_W, "in_contact": True}
              for k in range(n)]
    states = [{"step": k, "mode": "hold" if held_from is not None and k >= held_from
               else "run"} for k in range(n)]
    return Log(Path("synthetic.mcap"), topics={"forcerig/plant/truth": truths,
                                               "forcerig/plant/state": states})


def test_a_steady_force_with_the_commands_applied_has_converged() -> None:
    s = scenario.load("sweep-direct")
    fm = force_metrics(_log(s, None), s)
    assert fm.cls == "converged" and fm.held_window == 0.0
    assert stability(fm)[0]


def test_a_steady_force_while_the_arm_is_held_is_not_convergence() -> None:
    s = scenario.load("sweep-direct")
    n = s.n_steps + 1
    start = int(n * (1 - s.run.settle))
    fm = force_metrics(_log(s, start + int(0.5 * (n - start))), s)  # half the window held
    assert fm.cls == "held" and fm.held_window > HELD_MAX
    assert not stability(fm)[0]  # a bisection counts it on the unstable side
    brief = force_metrics(_log(s, n - 2), s)  # one held state at the end: still judged
    assert brief.cls == "converged"
