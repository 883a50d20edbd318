"""Section III reproduced (lockstep): rows III-1 to III-5.

Each test runs the row's plant, sensor and controller on the inproc transport (the
nodes' own code stepped in one process, bit for bit what the rig records: every row is
run on the rig too, by ``tests/test_inproc.py``), then reads the raw MCAP log itself and
holds it against the theory -- the same figures ``forcerig run`` prints, computed here
independently of its report code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from forcerig.controller.runner import controller_model
from forcerig.controller.section3 import theory
from forcerig.rig import scenario
from forcerig.rig.experiments.experiment import run_scenario
from forcerig.rig.launch.setup import Setup
from forcerig.rig.metrics.analysis import read_log

pytestmark = [pytest.mark.slow, pytest.mark.inproc]
INPROC = Setup(transport="inproc")


def tail(path: Path, topic: str, name: str, settle: float) -> np.ndarray:
    """One field of a topic over the last ``settle`` fraction of the log."""
    v = np.asarray([m[name] for m in read_log(path).get(topic)])
    return v[int(len(v) * (1 - settle)):]


def steady_q(path: Path, settle: float) -> np.ndarray:
    """Mean joint position over the last ``settle`` fraction of the log."""
    return tail(path, "plant/state", "q", settle).mean(axis=0)


def test_iii_1_joint_pd_settles_at_theta_ss_of_3_5(out: Path, no_leftovers: None) -> None:
    s = scenario.load("III-1")
    report = run_scenario(s, out, INPROC, progress=False)
    assert report.runs["base"].ok, report.runs["base"].failure
    model = controller_model(s)
    c = s.controller
    th = theory.theta_ss_joint_pd(model, np.asarray(c.q_d), np.asarray(c.kp),
                                  np.asarray(s.disturbance.force), "tip")
    q = steady_q(out, s.run.settle)
    assert np.max(np.abs(q - th)) < 1e-3
    # the force really moved the arm: far more than the tolerance
    assert np.max(np.abs(q - np.asarray(c.q_d))) > 20e-3
    assert report.ok, report.text()


def test_iii_2_task_pd_error_is_kp_inverse_f_in_two_configurations(
        out: Path, no_leftovers: None) -> None:
    s = scenario.load("III-2")
    report = run_scenario(s, out, INPROC, progress=False)
    F = np.asarray(s.disturbance.force)
    kp_lin = np.asarray(s.controller.kp_task)[3:]
    for name in s.variants:
        v = scenario.variant(s, name)
        tip = tail(out.with_name(f"run.{name}.mcap"), "plant/truth", "tip_W",
                   s.run.settle).mean(axis=0)
        x_d = controller_model(v).point_position(np.asarray(v.controller.q_d), "tip")
        dx = tip - x_d
        assert np.linalg.norm(dx - F / kp_lin) <= 0.02 * np.linalg.norm(F / kp_lin), name
    assert report.ok, report.text()


def test_iii_3_error_scales_as_inverse_kp(out: Path, no_leftovers: None) -> None:
    s = scenario.load("III-3")
    report = run_scenario(s, out, INPROC, progress=False)
    errs = {}
    for name in s.variants:
        v = scenario.variant(s, name)
        q = steady_q(out.with_name(f"run.{name}.mcap"), s.run.settle)
        errs[v.controller.kp_scale] = np.linalg.norm(q - np.asarray(v.controller.q_d))
    assert errs[1.0] / errs[2.0] == pytest.approx(2.0, rel=0.10)
    assert errs[1.0] / errs[4.0] == pytest.approx(4.0, rel=0.10)
    assert report.ok, report.text()


def test_iii_4_bounded_force_gives_proportional_ultimate_bound(
        out: Path, no_leftovers: None) -> None:
    s = scenario.load("III-4")
    report = run_scenario(s, out, INPROC, progress=False)
    bounds = {}
    for name in s.variants:
        p = tail(out.with_name(f"run.{name}.mcap"), "plant/truth", "p_dist_W", s.run.settle)
        assert np.all(np.isfinite(p))
        bounds[name] = np.max(np.linalg.norm(p - p.mean(axis=0), axis=1))
    assert bounds["amp_20N"] / bounds["amp_10N"] == pytest.approx(2.0, rel=0.10)
    assert report.ok, report.text()


def test_iii_5_hybrid_law_shrinks_the_error_at_the_elbow(out: Path, no_leftovers: None) -> None:
    s = scenario.load("III-5")
    report = run_scenario(s, out, INPROC, progress=False)
    errs = []
    for name in s.variants:
        v = scenario.variant(s, name)
        p_ss = tail(out.with_name(f"run.{name}.mcap"), "plant/truth", "p_dist_W",
                    s.run.settle).mean(axis=0)
        x_d = controller_model(v).point_position(np.asarray(v.controller.q_d), "elbow")
        errs.append(np.linalg.norm(p_ss - x_d))
    assert errs[0] > errs[1] > errs[2] > 0
    assert report.ok, report.text()
