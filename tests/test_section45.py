"""Sections IV and V reproduced (lockstep): rows IV-1 ... V-6.

Each test runs the row, every variant and its bisections (V-2, V-3, V-6), on the inproc
transport -- the nodes' own code, stepped in one process -- and asserts its report's
verdicts, plus one figure read straight from the raw log. That inproc records what the
rig records, bit for bit, every row on the rig included, is ``tests/test_inproc.py``'s.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forcerig.rig import scenario
from forcerig.rig.experiments.bisect import probe_log
from forcerig.rig.experiments.experiment import run_scenario
from forcerig.rig.launch.setup import Setup
from forcerig.rig.metrics.analysis import force_metrics, read_log

pytestmark = [pytest.mark.slow, pytest.mark.inproc]
INPROC = Setup(transport="inproc")


def run_row(row: str, out: Path):
    report = run_scenario(scenario.load(row), out, INPROC, progress=False)
    assert all(r.ok for r in report.runs.values()), {n: r.failure for n, r in
                                                     report.runs.items()}
    return report


def tip_shift(path: Path, settle: float) -> np.ndarray:
    tip = np.asarray([m["tip_W"] for m in read_log(path).get("plant/truth")])
    return tip[int(len(tip) * (1 - settle)):].mean(axis=0) - tip[0]


def bracket_swings(out: Path, report, name: str, scen) -> tuple[float, float]:
    """The force's swing (5-95 percentile range over the settle window, N, read straight
    from the plant's truth) in the logs of a bisection's final bracket: (its stable end,
    its unstable end). A run stopped at a limit swings over what it recorded."""
    b = report.bisections[name]
    stable_value = b.hi if b.stable_above else b.lo
    unstable_value = b.lo if b.stable_above else b.hi
    normal = np.asarray(scen.environment.normal, dtype=float)

    def swing(value: float) -> float:
        i = next(i for i, (v, _) in enumerate(b.probes) if v == value)
        truths = read_log(probe_log(out, b.variant, i)).get("plant/truth")
        f = np.asarray([m["f_contact_W"] for m in truths]) @ normal
        win = f[int(len(f) * (1 - scen.run.settle)):]
        return float(np.percentile(win, 95) - np.percentile(win, 5))

    return swing(stable_value), swing(unstable_value)


@pytest.mark.parametrize("row", ["IV-1", "IV-2", "IV-3", "IV-5"])
def test_impedance_rows(row: str, out: Path, no_leftovers: None) -> None:
    report = run_row(row, out)
    assert report.ok, report.text()
    s = scenario.load(row)
    shift = tip_shift(out, s.run.settle)
    assert np.linalg.norm(shift) > 5e-3  # the push really moved the tip


def test_iv_4_guarded_approach_stops_at_f_des(out: Path, no_leftovers: None) -> None:
    report = run_row("IV-4", out)
    s = scenario.load("IV-4")
    fm = force_metrics(read_log(out), s, 10.0)
    assert fm.first_contact_s is not None
    assert fm.mean_force_window == pytest.approx(10.0, rel=0.05)
    assert report.ok, report.text()


def test_iv_6_force_compensation(out: Path, no_leftovers: None) -> None:
    report = run_row("IV-6", out)
    s = scenario.load("IV-6")
    none = np.linalg.norm(tip_shift(out.with_name("run.none.mcap"), s.run.settle))
    exact = np.linalg.norm(tip_shift(out.with_name("run.exact.mcap"), s.run.settle))
    half = np.linalg.norm(tip_shift(out.with_name("run.approx_half.mcap"), s.run.settle))
    assert exact < 0.01 * none
    assert half == pytest.approx(none / 2, rel=0.1)
    assert report.ok, report.text()


def test_v_1_joint_pd_in_contact(out: Path, no_leftovers: None) -> None:
    report = run_row("V-1", out)
    assert report.ok, report.text()
    # the steady contact force of (5.4), read straight from the plant's truth
    s = scenario.load("V-1")
    f = np.asarray([m["f_contact_W"] for m in read_log(out).get("plant/truth")])
    f_end = float(np.linalg.norm(f[int(len(f) * (1 - s.run.settle)):].mean(axis=0)))
    check = next(c for c in report.all_checks() if "contact force" in c.quantity)
    assert f_end == pytest.approx(check.predicted, rel=0.02)
    assert f_end > 1.0  # the arm really pushes on the surface


def test_v_2_min_d_des_by_bisection_within_20_percent(out: Path, no_leftovers: None) -> None:
    report = run_row("V-2", out)
    b = report.bisections["base"]
    assert not b.failure
    pred = next(c for c in report.row if "smallest stable D_des" in c.quantity)
    assert abs(b.threshold - pred.predicted) <= 0.2 * pred.predicted
    stable, unstable = bracket_swings(out, report, "base", scenario.load("V-2"))
    assert unstable > 2 * stable  # the raw force: the unstable end swings, the stable does not
    assert report.ok, report.text()


def test_v_3_stiff_against_soft_surface(out: Path, no_leftovers: None) -> None:
    report = run_row("V-3", out)
    ratio = report.bisections["blackboard"].threshold / report.bisections["cardboard"].threshold
    assert 10 ** 0.5 <= ratio <= 10 ** 1.5  # "about an order of magnitude"
    s = scenario.load("V-3")
    for name in ("blackboard", "cardboard"):
        stable, unstable = bracket_swings(out, report, name, scenario.variant(s, name))
        assert unstable > 2 * stable, name
    assert report.ok, report.text()


def test_v_4_bouncing_below_the_bound(out: Path, no_leftovers: None) -> None:
    report = run_row("V-4", out)
    fm = force_metrics(read_log(out), scenario.load("V-4"))
    assert fm.contact_losses >= 3 and fm.contact_losses_window >= 1  # to the end, not at impact
    assert report.ok, report.text()


def test_v_5_direct_force_feedback_with_one_sample_delay(out: Path, no_leftovers: None) -> None:
    report = run_row("V-5", out)
    s = scenario.load("V-5")
    low = force_metrics(read_log(out.with_name("run.kf_0.5.mcap")), s)
    high = force_metrics(read_log(out.with_name("run.kf_1.5.mcap")), s)
    assert low.cls == "converged"
    assert low.mean_force_window == pytest.approx(10.0, rel=0.05)
    assert high.cls == "diverging"  # the force runs away (the plant stops it at a limit)
    assert np.isfinite(high.max_force)  # stopped by the plant's limits, never NaN
    assert report.ok, report.text()


def test_v_6_integral_force_feedback(out: Path, no_leftovers: None) -> None:
    report = run_row("V-6", out)
    b = report.bisections["stiff_small_kf"]
    pred = next(c for c in report.row if "largest stable K_F" in c.quantity)
    assert abs(b.threshold - pred.predicted) <= 0.2 * pred.predicted
    s = scenario.load("V-6")
    stable, unstable = bracket_swings(out, report, "stiff_small_kf",
                                      scenario.variant(s, "stiff_small_kf"))
    assert unstable > 2 * stable
    assert report.ok, report.text()


@pytest.mark.rig  # forcerig paper on the rig (its probes inproc)
def test_forcerig_paper_quick_subset(tmp_path: Path, no_leftovers: None) -> None:
    p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "paper", "--only", "III-1",
                        "--only", "V-5", "--out", str(tmp_path), "--no-progress"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "2 of 2 rows agree" in p.stdout
    assert "| verdict" in p.stdout.splitlines()[0]
    report = (tmp_path / "report.md").read_text()
    assert "## V-5" in report and "![V-5](V-5.png)" in report
    assert (tmp_path / "V-5.png").stat().st_size > 0
