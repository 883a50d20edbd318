"""The figures: one per experiment, and the latency figure of a log.

An experiment's figure shows the quantity its claim is about (the row's ``plot`` kind,
``rig/judging/series.py``) against time, with the theory's value overlaid, one panel per
variant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no display needed
import matplotlib.pyplot as plt
import numpy as np

from forcerig.bus.wire import schema
from forcerig.rig.judging.rows import row_of
from forcerig.rig.metrics.analysis import Log
from forcerig.rig.metrics.logtable import column
from forcerig.rig.scenario import Scenario


def plot_report(scen: Scenario, runs: dict[str, tuple[Scenario, Log, dict[str, Any]]],
                path: Path) -> Path:
    """Write the experiment's figure to ``path`` (PNG) and return it."""
    n = len(runs)
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n + 0.6), squeeze=False, sharex=True)
    for ax, (name, (v, log, pred)) in zip(axes[:, 0], runs.items(), strict=True):
        s = row_of(v).plot(log, v, pred)
        t = s.t
        ax.plot(t, s.y, lw=1.2, label="measured")
        ax.axhline(s.steady, color="C3", ls="--", lw=1, label=f"theory: {s.steady_label}")
        ax.set_ylabel(s.label)
        ax.set_title(f"{name}", fontsize=9, loc="left")
        truths = log.get(schema.TRUTH)  # the second axis on the truths' own times
        # columns, not a Python value a message (a 20-minute run's are 1.2M of them)
        tt = column(truths, "t", float)
        f = np.linalg.norm(column(truths, "f_dist_W", float).reshape(-1, 3), axis=1)
        if s.twin == "position" and truths:  # a force: where the tip is along the normal
            n = -np.asarray(v.environment.normal, dtype=float)
            n /= np.linalg.norm(n)
            tip = column(truths, "tip_W", float)
            ax2 = ax.twinx()
            ax2.plot(tt, 1000 * (tip - tip[0]) @ n, color="0.6", lw=0.8)
            ax2.set_ylabel("tip along n (mm)", color="0.5")
        elif np.any(f):  # the disturbance, where there is one
            ax2 = ax.twinx()
            ax2.plot(tt, f, color="0.6", lw=0.8)
            ax2.set_ylabel("|F| applied (N)", color="0.5")
        ax.legend(loc="lower right", fontsize=8)
    axes[-1, 0].set_xlabel("simulated time (s)")
    fig.suptitle(f"{scen.run.id}: {scen.run.title}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_latency(log: Log, path: Path) -> Path:
    """Histogram of every hop's latency, and the loop delay over the run, as a PNG."""
    from forcerig.rig.metrics.analysis import latency_samples, loop_delays

    hops = latency_samples(log)
    fig, (ax, axd) = plt.subplots(2, 1, figsize=(8.5, 7), height_ratios=[3, 2])
    every = [v for v in hops.values() if v.size]
    if every:
        lo = max(1.0, min(float(v.min()) for v in every) / 1e3)
        hi = max(float(v.max()) for v in every) / 1e3
        bins = np.geomspace(lo, max(hi, lo * 1.01), 60)
        for i, (name, v) in enumerate(hops.items()):
            if not v.size:
                continue
            us = v / 1e3
            ax.hist(np.clip(us, lo, None), bins=bins, histtype="step", lw=1.3, color=f"C{i}",
                    label=f"{name}: p50 {np.median(us):.0f}, p99 "
                          f"{np.percentile(us, 99):.0f} us")
        ax.set_xscale("log")
    ax.set_xlabel("latency (us, log scale)")
    ax.set_ylabel("messages")
    s = log.scenario
    ax.set_title(f"{log.path.name}: latency per hop ({s.run.clock})", fontsize=10)
    ax.set_ylim(0, ax.get_ylim()[1] * 1.6)  # room for the legend above the bars
    ax.legend(fontsize=7, loc="upper left")
    t, d = loop_delays(log)
    if d.size:
        axd.plot(t, d, ".", ms=2, color="C0")
        axd.set_ylim(-0.5, max(4, min(int(d.max()), 20)) + 0.5)
    axd.set_xlabel("simulated time (s)")
    axd.set_ylabel("loop delay (samples)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
