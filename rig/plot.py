"""One picture per experiment: the error the claim is about, against time, with the
theory's prediction overlaid, one panel per variant."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no display needed
import matplotlib.pyplot as plt
import numpy as np

from forcerig.rig.analysis import Log
from forcerig.rig.scenario import Scenario


def error_series(log: Log, scen: Scenario, pred: dict[str, Any]) -> tuple[np.ndarray, np.ndarray,
                                                                         str, float]:
    """(t, error, label, predicted steady value) of the quantity the row is about."""
    truths = log.get("plant/truth")
    t = np.asarray([m["t"] for m in truths])
    law = scen.controller.law
    row = scen.run.id
    force_row = (row.startswith("V-") or row == "IV-4" or law.startswith("force_"))
    if force_row:
        n = -np.asarray(scen.environment.normal, dtype=float)
        n /= np.linalg.norm(n)
        f = -np.asarray([m["f_contact_W"] for m in truths]) @ n
        target = (pred.get("contact force (5.4), N") or pred.get("contact force, N")
                  or scen.controller.f_des)
        return t, f, "force on the surface (N)", float(target)
    if row.startswith("IV-"):
        tip = np.asarray([m["tip_W"] for m in truths])
        key = next(k for k in pred if "displacement" in k or "tip error" in k)
        return (t, np.linalg.norm(tip - tip[0], axis=1), "|x_tip - x_tip(0)| (m)",
                float(np.linalg.norm(pred[key])))
    if scen.disturbance.kind == "sinusoid":
        p = np.asarray([m["p_dist_W"] for m in truths])
        ref = np.asarray(pred["point_ss"])
        return (t, np.linalg.norm(p - ref, axis=1), "|x_point - x_ss| (m)",
                float(pred["bound (3.11), linearised"]))
    if law == "joint_pd":
        q = np.asarray([m["q"] for m in log.get("plant/state")])
        e = np.linalg.norm(q - np.asarray(scen.controller.q_d), axis=1)
        th = np.asarray(pred["theta_ss (3.5)"])
        return t[: len(e)], e, "|theta - theta_d| (rad)", float(
            np.linalg.norm(th - np.asarray(scen.controller.q_d)))
    if law == "task_pd":
        x = np.asarray([m["tip_W"] for m in truths])
        return (t, np.linalg.norm(x - np.asarray(pred["tip_d"]), axis=1), "|x_tip - x_d| (m)",
                float(np.linalg.norm(pred["dx_ss (3.9b)"])))
    p = np.asarray([m["p_dist_W"] for m in truths])
    return (t, np.linalg.norm(p - np.asarray(pred["point_d"]), axis=1),
            f"|x_{scen.disturbance.point} - x_d| (m)", float(pred["point_error"]))


def plot_report(scen: Scenario, runs: dict[str, tuple[Scenario, Log, dict[str, Any]]],
                path: Path) -> Path:
    """Write the experiment's figure to ``path`` (PNG) and return it."""
    n = len(runs)
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n + 0.6), squeeze=False, sharex=True)
    for ax, (name, (v, log, pred)) in zip(axes[:, 0], runs.items(), strict=True):
        t, e, label, steady = error_series(log, v, pred)
        ax.plot(t, e, lw=1.2, label="measured")
        kind = ("bound" if v.disturbance.kind == "sinusoid" else
                "f_des" if (v.run.id.startswith("V-") and v.run.id != "V-1")
                or v.controller.law.startswith("force_") else "steady state")
        ax.axhline(steady, color="C3", ls="--", lw=1, label=f"theory: {kind}")
        ax.set_ylabel(label)
        ax.set_title(f"{name}", fontsize=9, loc="left")
        f = np.asarray([np.linalg.norm(m["f_dist_W"]) for m in log.get("plant/truth")])
        if (v.run.id.startswith(("V-", "IV-4"))
                or v.controller.law.startswith("force_")):  # force rows: position too
            n = -np.asarray(v.environment.normal, dtype=float)
            n /= np.linalg.norm(n)
            tip = np.asarray([m["tip_W"] for m in log.get("plant/truth")])
            ax2 = ax.twinx()
            ax2.plot(t, 1000 * (tip[: len(t)] - tip[0]) @ n, color="0.6", lw=0.8)
            ax2.set_ylabel("tip along n (mm)", color="0.5")
        elif np.any(f):  # the disturbance, where there is one
            ax2 = ax.twinx()
            ax2.plot(t, f[: len(t)], color="0.6", lw=0.8)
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
    from forcerig.rig.analysis import latency_samples, loop_delays

    hops = latency_samples(log)
    fig, (ax, axd) = plt.subplots(2, 1, figsize=(8.5, 7), height_ratios=[3, 2])
    every = [v for v in hops.values() if v]
    if every:
        lo = max(1.0, min(min(v) for v in every) / 1e3)
        hi = max(max(v) for v in every) / 1e3
        bins = np.geomspace(lo, max(hi, lo * 1.01), 60)
        for i, (name, v) in enumerate(hops.items()):
            if not v:
                continue
            us = np.asarray(v) / 1e3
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
