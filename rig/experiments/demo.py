"""``forcerig demo``: the time-delay instability of direct force feedback, shown.

The three runs of ``scenarios/demo.toml`` -- direct force feedback (5.20) with K_F < 1
and K_F > 1, and integral force feedback (5.22) -- pressing the tool on a rigid table,
by default in realtime, where the only delay in the force loop is what Zenoh and CAN
really take. Each run is judged twice: against the paper's claim (direct: K_F < 1
converges, K_F > 1 diverges with any delay; integral: holds f_des) and against the
sampled-data theory at the timing the run had. Both verdicts are
printed side by side with the measured delay, and one figure shows force against time
for the three runs (plus the loop delay each saw).

Each run is judged at its own timing: the sampled-data theory is replayed with the delays
the run had, step by step (``rig.judging.timing``), and a run agrees when its measured class
is the replay's and the replay's is the paper's. The run's overruns, clock slips and
delays are its timing quality, shown beside it; the row says "timing not met" -- never a
plain "DISAGREES" -- only where the replay cannot stand for the run: its class is not the
paper's claim (the machine's timing changed what the theory predicts), the plant was not
running in realtime, or the watchdog held the arm. The demo then exits non-zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from forcerig.bus.wire import schema
from forcerig.rig import scenario as scen_mod
from forcerig.rig.judging.claims import class_agrees
from forcerig.rig.judging.timing import NOT_MET
from forcerig.rig.metrics.analysis import (
    force_metrics,
    loop_delays,
    merge_solver_gaps,
    read_log,
)
from forcerig.rig.metrics.logtable import column
from forcerig.rig.scenario import Scenario

if TYPE_CHECKING:
    from forcerig.rig.launch.setup import Setup
    from forcerig.rig.recording.recorder import LiveSink

LAW_NAMES = {"force_direct": "direct (5.20)", "force_integral": "integral (5.22)"}


@dataclass
class DemoRow:
    """One run of the demo, measured and predicted."""

    variant: str
    law: str
    k_f: float
    delay_p50: float  # loop delay, samples (median over the run)
    delay_p99: float
    delay_max: int
    rtt_p50_us: float  # state sent -> its command at the plant, us
    measured: str  # force class: converged / oscillating / bouncing / diverging
    mean_force: float | None
    paper: str  # what the paper's claim says: converged / unstable
    sampled: str  # what the sampled-data theory at this run's timing says (its replay)
    radius: float  # the replay's growth per sample
    ok: bool  # measured agrees with the replay, and the replay with the paper's claim
    log: Path = field(default_factory=Path)
    timing: str = ""  # why the replay cannot stand for the run ((a), (b), (c)); "" = it does
    quality: str = ""  # the run's timing in a few words: overruns, slips, F/T age
    fixed_radius: float = math.nan  # the fixed-delay theory at the median delay
    overruns: int = 0
    clock_slips: int = 0
    ft_age: dict[str, int] = field(default_factory=dict)  # samples: steps

    @property
    def timing_ok(self) -> bool:
        """The replay stands for the run: its verdict is a measurement of the law."""
        return not self.timing

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        d = dict(self.__dict__)
        d["log"] = str(self.log)
        return d


def paper_claim(law: str, k_f: float) -> str:
    """The paper's verdict for a force law on a rigid surface with some delay."""
    if law == "force_direct":
        return "converged" if k_f < 1 else "unstable"
    return "converged"  # (5.22) on a rigid surface: robust to delay for a small gain


def judge(v: Scenario, path: Path) -> DemoRow:
    """Measure one run's log and hold it against the paper and the sampled-data theory
    at the run's own timing (``rig.judging.timing``: its replay)."""
    from forcerig.rig.judging.timing import judge as judge_timing
    from forcerig.rig.metrics.analysis import latency

    log = read_log(path)
    fm = force_metrics(log, v)
    d = loop_delays(log)[1]
    lat = latency(log).get("end to end (state sent -> its command at the plant)")
    t = judge_timing(log, v)
    r = t.replay
    replayed = r.cls if r is not None and r.cls else "no replay"
    measured = fm.cls
    paper = paper_claim(v.controller.law, v.controller.k_f)
    ft = {int(k.rstrip("+")): n for k, n in t.ft_age.items()}
    ft_p50 = _p50(ft)
    quality = (f"{t.overruns} late, {t.clock_slips} slips" if v.run.clock == "realtime"
               else "lockstep") + (f"; F/T p50 {ft_p50}" if ft_p50 is not None else "")
    return DemoRow(
        variant="", law=v.controller.law, k_f=v.controller.k_f,
        delay_p50=float(np.median(d)) if d.size else math.nan,
        delay_p99=float(np.percentile(d, 99)) if d.size else math.nan,
        delay_max=int(d.max()) if d.size else -1,
        rtt_p50_us=math.nan if lat is None or lat.p50_us is None else lat.p50_us,
        measured=measured, mean_force=fm.mean_force_window, paper=paper,
        sampled=replayed, radius=r.radius if r is not None else math.nan,
        ok=class_agrees(replayed, measured) and replayed == paper, log=path,
        timing=t.not_met, quality=quality,
        fixed_radius=t.fixed_radius if t.fixed_radius is not None else math.nan,
        overruns=t.overruns, clock_slips=t.clock_slips, ft_age=t.ft_age)


def _p50(hist: dict[int, int]) -> int | None:
    """The median of a histogram {value: count}."""
    total = sum(hist.values())
    run = 0
    for k in sorted(hist):
        run += hist[k]
        if 2 * run >= total:
            return k
    return None


def table(rows: list[DemoRow]) -> str:
    """The side-by-side verdicts."""
    head = (f"{'law':16s} {'K_F':>5s}  {'loop delay, samples':22s} {'RTT p50':>8s}  "
            f"{'timing':27s} {'paper says':11s} {'theory at its timing':22s} "
            f"{'measured':20s} verdict")
    lines = [head, "-" * len(head)]
    for r in rows:
        delay = f"p50 {r.delay_p50:.3g}, p99 {r.delay_p99:.3g}, max {r.delay_max}"
        f = f" ({r.mean_force:.1f} N)" if r.mean_force is not None and r.measured == \
            "converged" else ""
        lines.append(
            f"{LAW_NAMES.get(r.law, r.law):16s} {r.k_f:5g}  {delay:22s} "
            f"{r.rtt_p50_us:6.0f}us  {r.quality:27s} {r.paper:11s} "
            f"{r.sampled + f' (|z| {r.radius:.3f})':22s} {r.measured + f:20s} "
            f"{NOT_MET if not r.timing_ok else 'agrees' if r.ok else 'DISAGREES'}")
    for r in rows:
        if not r.timing_ok:
            lines.append(f"  timing not met in {r.variant or r.law} (K_F {r.k_f:g}), so its "
                         f"verdict is not a measurement of the law: {r.timing}")
    return "\n".join(lines)


def plot(rows: list[DemoRow], scen: Scenario, path: Path) -> Path:
    """Force against time for every run, and the loop delay each one saw."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axe, axd) = plt.subplots(3, 1, figsize=(9, 10), height_ratios=[3, 2.2, 1.3])
    n = -np.asarray(scen.environment.normal, dtype=float)
    n /= np.linalg.norm(n)
    for i, r in enumerate(rows):
        log = read_log(r.log)
        truths = log.get(schema.TRUTH)
        t = column(truths, "t", float)
        f = -column(truths, "f_contact_W", float) @ n
        contact = column(truths, "in_contact", bool)
        f, _, _ = merge_solver_gaps(f, contact)
        label = (f"{LAW_NAMES.get(r.law, r.law)}, K_F = {r.k_f:g}: {r.measured}")
        ax.plot(t, f, lw=1.1, color=f"C{i}", label=label)
        if contact.any():  # the error on a log scale: growth and decay are straight lines
            k0 = int(np.argmax(contact))
            err = np.abs(f[k0:] - scen.controller.f_des)
            end = f"; stopped at {f[-1]:.0f} N" if r.measured == "diverging" else ""
            axe.semilogy(t[k0:] - t[k0], np.maximum(err, 1e-3), lw=0.9, color=f"C{i}",
                         label=f"{LAW_NAMES.get(r.law, r.law)}, K_F = {r.k_f:g}{end}")
        d = loop_delays(log)[1]
        if d.size:
            bins = np.arange(0, min(int(d.max()), 12) + 2) - 0.5
            axd.hist(np.minimum(d, 12), bins=bins, histtype="step", lw=1.4, color=f"C{i}",
                     label=f"K_F = {r.k_f:g}: p50 {r.delay_p50:g}")
    f_des = scen.controller.f_des
    ax.axhline(f_des, color="k", ls="--", lw=0.8, label=f"f_des = {f_des:g} N")
    ax.set_ylim(-2, 4 * f_des)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("force on the surface (N)")
    ax.legend(fontsize=8, loc="lower right")
    axe.set_ylim(1e-3, 1e3)
    axe.set_xlabel("time since first contact (s)")
    axe.set_ylabel("|f - f_des| (N)")
    axe.legend(fontsize=8, loc="upper right")
    ax.set_title(f"{scen.run.title}\n({scen.run.clock}; clipped at {4 * f_des:g} N)",
                 fontsize=10)
    axd.set_xlabel("loop delay: age of the state behind the applied command (samples of "
                   f"{scen.run.dt * 1e3:g} ms)")
    axd.set_ylabel("commands")
    axd.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_demo(scen: Scenario, outdir: Path, setup: Setup | None = None, *,
             progress: bool = True, live: LiveSink | None = None
             ) -> tuple[list[DemoRow], Path, Any]:
    """Run every variant, judge each, write the figure: (rows, figure, run report).

    ``setup`` and ``live``: as for every run of ``rig.experiments.experiment.run_scenario``.
    """
    from forcerig.rig.experiments.experiment import run_scenario

    outdir.mkdir(parents=True, exist_ok=True)
    report = run_scenario(scen, outdir / f"{scen.run.id}.mcap", setup, progress=progress,
                          live=live)
    rows = []
    for name, res in report.runs.items():
        if not res.ok:
            continue
        v = scen if name == "base" else scen_mod.variant(scen, name)
        row = judge(v, Path(res.out))
        row.variant = name
        rows.append(row)
    fig = plot(rows, scen, outdir / f"{scen.run.id}-force.png") if rows else outdir
    return rows, fig, report
