"""``forcerig sweep``: a grid of real runs over one or two scenario values, as a stability map.

``--vary controller.k_f=0.2:3:12 --vary link.command.delay=0:5ms:6`` runs every point of
the grid (lockstep, a child process per point, two at a time), classifies each from its
own log (:func:`rig.analysis.force_metrics`: converged / oscillating / bouncing /
diverging; stable = converged or a decaying oscillation, as the bisections judge), and
holds it against the theory at that point: the paper's continuous-time verdict and the
sampled-data one (the force loop at the point's loop delay, and the position tracker it
rides on). Writes a CSV of the points and a PNG map with both theories' boundaries, and
reports the share of points the sampled-data theory got right -- over all points and
over those away from its boundary (no neighbour on the grid predicted differently).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import re
import signal
import sys
import tempfile
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from forcerig.errors import ConfigError, RigError
from forcerig.rig import scenario as scen_mod
from forcerig.rig.scenario import Scenario

_TIME_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_VALUE = re.compile(rf"^\s*({_NUM})\s*(s|ms|us)?\s*$")


@dataclass(frozen=True)
class Axis:
    """One varied value: its scenario key and the grid's values (SI units)."""

    key: str
    values: tuple[float, ...]
    unit: str = ""  # the unit the user wrote (for labels)

    @property
    def label(self) -> str:
        """Axis label for plots and tables."""
        return f"{self.key} ({self.unit})" if self.unit else self.key

    def shown(self, v: float) -> float:
        """A value in the unit the user wrote."""
        return v / _TIME_UNITS[self.unit] if self.unit else v


def _number(text: str, key: str) -> tuple[float, str]:
    m = _VALUE.match(text)
    if not m:
        raise ConfigError(f"expected a number (times may take s, ms, us), got {text!r}",
                          key=f"option.vary {key}")
    unit = m.group(2) or ""
    return float(m.group(1)) * _TIME_UNITS[unit], unit


def parse_vary(arg: str, base: Scenario) -> Axis:
    """``KEY=LO:HI:N`` (N values, linear; ``:log`` for geometric) or ``KEY=A,B,C``."""
    key, sep, spec = arg.partition("=")
    key = key.strip()
    if not sep or not spec.strip():
        raise ConfigError("expected KEY=LO:HI:N or KEY=A,B,C, e.g. controller.k_f=0.2:3:12",
                          key=f"option.vary {arg}")
    parts = key.split(".")
    is_link = len(parts) == 3 and parts[0] == "link"
    if not is_link and not scen_mod.is_number_key(base, key):
        raise ConfigError("must name a number of the scenario (e.g. controller.k_f), of its "
                          "law's parameters (e.g. controller.params.k_p) or a link "
                          "impairment (e.g. link.command.delay)", key=f"option.vary {key}")
    if "," in spec:
        vals = [_number(t, key) for t in spec.split(",")]
        values = [v for v, _ in vals]
        unit = next((u for _, u in vals if u), "")
    else:
        bits = spec.split(":")
        scale = "lin"
        if len(bits) == 4 and bits[3].strip() in ("lin", "log"):
            scale = bits.pop().strip()
        if len(bits) != 3:
            raise ConfigError("expected LO:HI:N[:log] or A,B,C", key=f"option.vary {key}")
        (lo, u_lo), (hi, u_hi) = _number(bits[0], key), _number(bits[1], key)
        unit = u_lo or u_hi
        try:
            n = int(bits[2])
        except ValueError:
            raise ConfigError(f"N must be an integer >= 1, got {bits[2]!r}",
                              key=f"option.vary {key}") from None
        if n < 1 or not hi >= lo:
            raise ConfigError(f"need N >= 1 and HI >= LO, got {spec!r}", key=f"option.vary {key}")
        if scale == "log":
            if lo <= 0:
                raise ConfigError("a :log axis needs LO > 0", key=f"option.vary {key}")
            values = list(np.geomspace(lo, hi, n)) if n > 1 else [lo]
        else:
            values = list(np.linspace(lo, hi, n)) if n > 1 else [lo]
    axis = Axis(key, tuple(round(float(v), 12) for v in values), unit)
    # every value must make a valid scenario: refuse now, not after an hour of runs
    for v in (axis.values[0], axis.values[-1]):
        point(base, {key: v})
    return axis


def point(base: Scenario, values: dict[str, float]) -> Scenario:
    """The scenario at one grid point (validated)."""
    over: dict[str, Any] = {}
    for k, v in values.items():
        sec, _, name = k.partition(".")
        cls = scen_mod.SECTIONS.get(sec) if sec != "link" or k.count(".") == 1 else None
        hints = typing.get_type_hints(cls) if cls else {}
        over[k] = round(v) if hints.get(name) is int else v
    return scen_mod.with_overrides(base, over, "option.vary")


# -- the theory at one point -------------------------------------------------------
_TRACKER: dict[str, float] = {}
"""Tracker radius by what it depends on (the map's fine grid asks again and again)."""


def _tracker_radius(s: Scenario) -> float:
    from forcerig.rig.judging.verdict import tracker_radius

    c = msgspec.to_builtins(s.controller)
    for name in ("k_f", "f_des", "d_des_n", "switch_force", "approach_speed"):
        c.pop(name, None)  # the force law's values: not the tracker's
    key = json.dumps([c, msgspec.to_builtins(s.plant), s.run.dt,
                      scen_mod.tracker_delay_steps(s)], sort_keys=True, default=str)
    if key not in _TRACKER:
        _TRACKER[key] = tracker_radius(s)[0]
    return _TRACKER[key]


def predicted(s: Scenario) -> dict[str, Any]:
    """The paper's continuous verdict and the sampled-data one at a point (a user's law:
    its own theory's, as both, or None for neither when it gives none)."""
    from forcerig.controller import theory_force as tf
    from forcerig.controller.config import PAPER_LAWS
    from forcerig.rig.judging.claims import p_law_theory
    from forcerig.rig.judging.contact_theory import arm_radius, force_loop, gains

    if s.controller.law not in PAPER_LAWS:
        stable = p_law_theory(s).get("stable (law's theory)")
        return {"continuous": stable, "sampled": stable, "radius_force": math.nan,
                "radius_tracker": math.nan, "delay_samples": scen_mod.loop_delay_steps(s)}
    loop = force_loop(s)
    g = gains(s)
    d = scen_mod.loop_delay_steps(s)
    r_force = (tf.sampled_radius(loop, g, s.run.dt, d) if loop.rigid else arm_radius(s))
    r_track = _tracker_radius(s)
    return {"continuous": bool(tf.continuous_stable(loop, g)),
            "sampled": bool(r_force < 1.0 and r_track < 1.0),
            "radius_force": float(r_force), "radius_tracker": float(r_track),
            "delay_samples": d}


# -- one point, in a child process ---------------------------------------------------
def run_point(s: Scenario, out: Path) -> dict[str, Any]:
    """Run one point (lockstep) and classify it from its log."""
    from forcerig.rig.experiments.bisect import stability
    from forcerig.rig.launch.orchestrator import Orchestrator
    from forcerig.rig.metrics.analysis import ANALYSED, force_metrics, read_log

    r = Orchestrator(s, out, progress=False).run()
    if not r.ok:
        return {"ok": False, "error": r.failure, "log": str(out)}
    fm = force_metrics(read_log(out, ANALYSED), s)
    stable, label = stability(fm)
    return {"ok": True, "stable": stable, "label": label, "class": fm.cls,
            "mean_force": fm.mean_force_window, "swing": fm.swing_window,
            "contact_losses": fm.contact_losses, "log": str(out)}


def _point_main(argv: list[str]) -> int:
    """``python -m forcerig.rig.experiments.sweep point CONFIG.json OUT.mcap``: one point,
    JSON on stdout."""
    cfg, out = Path(argv[0]), Path(argv[1])
    s = scen_mod.from_json(cfg.read_text())
    try:
        res = run_point(s, out)
    except RigError as e:
        res = {"ok": False, "error": str(e), "log": str(out)}
    print(json.dumps(res))
    return 0


# -- the grid ------------------------------------------------------------------------
@dataclass
class Sweep:
    """A finished sweep: its axes and, per point, the measurement and the theory."""

    scen: Scenario
    axes: list[Axis]
    points: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0

    def grid_index(self) -> dict[tuple[int, ...], dict[str, Any]]:
        """Points by their index on the grid."""
        return {tuple(p["index"]): p for p in self.points}

    def near_boundary(self, p: dict[str, Any]) -> bool:
        """Whether a grid neighbour of ``p`` is predicted (sampled-data) otherwise."""
        idx = self.grid_index()
        for dim in range(len(self.axes)):
            for step in (-1, 1):
                j = list(p["index"])
                j[dim] += step
                q = idx.get(tuple(j))
                if q is not None and q["predicted"]["sampled"] != p["predicted"]["sampled"]:
                    return True
        return False

    def accuracy(self) -> dict[str, Any]:
        """How many measured points each theory predicted right."""
        done = [p for p in self.points if p["measured"].get("ok")]
        away = [p for p in done if not self.near_boundary(p)]

        def share(ps: list[dict[str, Any]], which: str) -> dict[str, Any]:
            ps = [p for p in ps if p["predicted"][which] is not None]  # a law with no theory
            right = sum(1 for p in ps if p["predicted"][which] == p["measured"]["stable"])
            return {"right": right, "of": len(ps),
                    "share": right / len(ps) if ps else math.nan}

        return {"sampled": share(done, "sampled"), "sampled_away": share(away, "sampled"),
                "continuous": share(done, "continuous"),
                "failed_runs": len(self.points) - len(done)}


def run_sweep(base: Scenario, axes: list[Axis], outdir: Path, *, workers: int = 2,
              progress: bool = True, cluster: str = "local", scheduler: str = "",
              allow_remote: bool = False) -> Sweep:
    """Run every point of the grid (lockstep), ``workers`` at a time.

    ``cluster``, ``scheduler``: the engine (:func:`rig.cluster.run_jobs`), a child
    process per point on this machine or a task per point on a Dask cluster; on Dask the
    points' configurations are written under ``outdir`` (which its workers must reach).
    """
    from tqdm import tqdm

    from forcerig.rig.launch.cluster import check_engine, run_jobs

    check_engine(cluster)
    base = scen_mod.with_overrides(base, {"run.clock": "lockstep"}, "sweep")
    if scheduler:
        outdir = outdir.absolute()  # a relative path means another folder on another host
    outdir.mkdir(parents=True, exist_ok=True)
    sw = Sweep(base, axes)
    jobs: dict[str, list[str]] = {}
    tmp = Path(tempfile.mkdtemp(prefix=".forcerig-sweep-" if cluster == "dask" else
                                "forcerig-sweep-", dir=outdir if cluster == "dask" else None))
    for index in itertools.product(*(range(len(a.values)) for a in axes)):
        values = {a.key: a.values[i] for a, i in zip(axes, index, strict=True)}
        s = point(base, values)
        name = "_".join(f"{i}" for i in index)
        cfg = tmp / f"{name}.json"
        cfg.write_text(s.to_json())
        sw.points.append({"index": list(index), "values": values, "name": name,
                          "predicted": predicted(s), "measured": {}})
        jobs[name] = [sys.executable, "-m", "forcerig.rig.experiments.sweep", "point", str(cfg),
                      str(outdir / f"{base.run.id}.{name}.mcap")]
    by_name = {p["name"]: p for p in sw.points}
    bar = tqdm(total=len(jobs), unit="run", desc=f"sweep {base.run.id}", disable=not progress)

    def done(name: str, res: dict[str, Any]) -> None:
        res.pop("stderr", None)
        by_name[name]["measured"] = res
        p = by_name[name]
        right = res.get("ok") and p["predicted"]["sampled"] == res["stable"]
        bar.set_postfix_str(f"{res.get('label', 'FAILED')} ({'as' if right else 'NOT as'} "
                            "predicted)")
        bar.update(1)

    t0 = time.monotonic()
    try:
        run_jobs(jobs, done, cluster=cluster, workers=workers, scheduler=scheduler,
                 allow_remote=allow_remote)
    finally:
        bar.close()
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
    sw.wall_s = time.monotonic() - t0
    return sw


def write_json(sw: Sweep, path: Path) -> Path:
    """The whole sweep (scenario, axes, points) as JSON, so the map can be redrawn."""
    path.write_text(json.dumps({
        "scenario": json.loads(sw.scen.to_json()),
        "axes": [{"key": a.key, "values": list(a.values), "unit": a.unit} for a in sw.axes],
        "points": sw.points, "wall_s": sw.wall_s}, indent=1, default=str))
    return path


def read_json(path: Path) -> Sweep:
    """A sweep written by :func:`write_json` (``forcerig sweep --replot DIR``)."""
    if not path.is_file():
        raise RigError(f"no sweep results at {path} (run forcerig sweep first)")
    data = json.loads(path.read_text())
    scen = scen_mod.from_json(json.dumps(data["scenario"]))
    axes = [Axis(a["key"], tuple(a["values"]), a["unit"]) for a in data["axes"]]
    return Sweep(scen, axes, data["points"], data.get("wall_s", 0.0))


def write_csv(sw: Sweep, path: Path) -> Path:
    """One row per point: the values, the measurement, both predictions."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([a.key for a in sw.axes] + [
            "measured", "stable", "mean_force_N", "swing_N", "contact_losses",
            "predicted_sampled_stable", "predicted_continuous_stable", "radius_force",
            "radius_tracker", "loop_delay_samples", "near_boundary", "log"])
        for p in sw.points:
            m, pr = p["measured"], p["predicted"]
            w.writerow([p["values"][a.key] for a in sw.axes] + [
                m.get("label", "FAILED: " + str(m.get("error", ""))), m.get("stable", ""),
                m.get("mean_force", ""), m.get("swing", ""), m.get("contact_losses", ""),
                pr["sampled"], pr["continuous"], f"{pr['radius_force']:.6f}",
                f"{pr['radius_tracker']:.6f}", pr["delay_samples"], sw.near_boundary(p),
                m.get("log", "")])
    return path


MARKERS = {"converged": ("o", "C2"), "oscillating, decaying": ("o", "C8"),
           "oscillating, persisting": ("s", "C1"), "bouncing": ("^", "C4"),
           "diverging": ("X", "C3")}


def _boundary_field(sw: Sweep, which: str, n: int = 41) -> tuple[np.ndarray, ...]:
    """The theory's verdict on a fine grid spanning the map (for its contour)."""
    ax, ay = sw.axes[0], sw.axes[1]
    xs = np.linspace(ax.values[0], ax.values[-1], n)
    ys = np.linspace(ay.values[0], ay.values[-1], n)
    z = np.zeros((n, n))
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            try:
                z[j, i] = float(predicted(point(sw.scen, {ax.key: x, ay.key: y}))[which])
            except ConfigError:
                z[j, i] = math.nan
    return xs, ys, z


def plot_map(sw: Sweep, path: Path) -> Path:
    """The stability map: measured classes as markers, the two theories as boundaries."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 6))
    two = len(sw.axes) == 2
    ax_x = sw.axes[0]
    seen: set[str] = set()
    for p in sw.points:
        m = p["measured"]
        label = m.get("label", "run failed")
        marker, color = MARKERS.get(label, ("x", "k"))
        x = ax_x.shown(p["values"][ax_x.key])
        y = sw.axes[1].shown(p["values"][sw.axes[1].key]) if two else 0.0
        wrong = m.get("ok") and p["predicted"]["sampled"] != m["stable"]
        ax.scatter([x], [y], marker=marker, c=color, s=70,
                   edgecolors="k" if wrong else "none", linewidths=1.5,
                   label=None if label in seen else label, zorder=3)
        seen.add(label)
    if two:
        ay = sw.axes[1]
        for which, style, color, width, name in (
                ("sampled", "-", "k", 2.4, "sampled-data theory (rig timing)"),
                ("continuous", "--", "C0", 1.4, "paper (continuous-time)")):
            xs, ys, z = _boundary_field(sw, which)
            if np.nanmin(z) < 0.5 < np.nanmax(z):
                ax.contour(ax_x.shown(xs), ay.shown(ys), z, levels=[0.5], colors=color,
                           linestyles=style, linewidths=width, zorder=2)
                ax.plot([], [], color=color, ls=style, lw=width, label=f"{name} boundary")
            else:
                ax.plot([], [], color=color, ls=style, lw=width,
                        label=f"{name}: no boundary in this range")
        ax.set_ylabel(ay.label)
    ax.set_xlabel(ax_x.label)
    acc = sw.accuracy()
    a, b = acc["sampled"], acc["sampled_away"]
    ax.set_title(f"{sw.scen.run.id}: {sw.scen.controller.law}, lockstep, {len(sw.points)} runs\n"
                 f"sampled-data theory right at {a['right']}/{a['of']} points, "
                 f"{b['right']}/{b['of']} away from its boundary (ringed: predicted wrong)",
                 fontsize=9)
    for axis, set_lim in ((sw.axes[0], ax.set_xlim), (sw.axes[1] if two else None, ax.set_ylim)):
        if axis is not None:  # room around the outer points (contour draws tight)
            lo, hi = axis.shown(axis.values[0]), axis.shown(axis.values[-1])
            pad = 0.06 * (hi - lo or 1.0)
            set_lim(lo - pad, hi + pad)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary(sw: Sweep) -> str:
    """The terminal report."""
    acc = sw.accuracy()
    a, b, c = acc["sampled"], acc["sampled_away"], acc["continuous"]
    lines = [f"{sw.scen.run.id}: {len(sw.points)} runs in {sw.wall_s:.0f} s"]
    head = [a_.label for a_ in sw.axes] + ["measured", "sampled-data", "paper"]
    lines.append("  " + " | ".join(f"{h:>22s}" for h in head))
    for p in sw.points:
        m, pr = p["measured"], p["predicted"]
        vals = [f"{ax.shown(p['values'][ax.key]):22.4g}" for ax in sw.axes]
        mark = "" if not m.get("ok") or pr["sampled"] == m["stable"] else "  <- not as predicted"
        cells = [*vals, f"{m.get('label', 'FAILED'):>22s}",
                 f"{'stable' if pr['sampled'] else 'unstable':>22s}",
                 f"{'stable' if pr['continuous'] else 'unstable':>22s}"]
        lines.append("  " + " | ".join(cells) + mark)
    lines.append(f"sampled-data theory: right at {a['right']} of {a['of']} points "
                 f"({100 * a['share']:.0f}%); away from its boundary {b['right']} of {b['of']} "
                 f"({100 * b['share']:.0f}%)")
    lines.append(f"paper's continuous-time theory: right at {c['right']} of {c['of']} points "
                 f"({100 * c['share']:.0f}%)")
    if acc["failed_runs"]:
        lines.append(f"{acc['failed_runs']} run(s) failed: see the CSV's log column")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m forcerig.rig.experiments.sweep point ...`` (the per-point
    child)."""
    args = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C stops the point cleanly
    if len(args) == 3 and args[0] == "point":
        return _point_main(args[1:])
    argparse.ArgumentParser(prog="python -m forcerig.rig.experiments.sweep").error(
        "usage: python -m forcerig.rig.experiments.sweep point CONFIG.json OUT.mcap "
        "(use forcerig sweep)")
    return 2


if __name__ == "__main__":
    sys.exit(main())
