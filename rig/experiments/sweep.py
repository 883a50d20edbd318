"""``forcerig sweep``: a grid of real runs over one to three scenario values, as a stability map.

``--vary controller.k_f=0.2:3:12 --vary link.command.delay=0:5ms:6`` runs every point of
the grid (lockstep, a child process per point, two at a time, or a task per point on a
Dask cluster), classifies each from its
own log (:func:`rig.analysis.force_metrics`: converged / oscillating / bouncing /
diverging; stable = converged or a decaying oscillation, as the bisections judge), and
holds it against the theory at that point: the paper's continuous-time verdict and the
sampled-data one (the force loop at the point's loop delay, and the position tracker it
rides on). Writes a CSV and a Parquet table of the points and a PNG map with both
theories' boundaries, and reports the share of points the sampled-data theory got right
-- over all points, over those away from its boundary (no neighbour on the grid predicted
differently) and over those next to it. A third ``--vary`` makes the grid a cube: the map
is then a row of slices, one per value of the third axis, each with its own boundaries.

Each point's result is kept in ``points/NAME.json`` beside its log as soon as it is
measured, with a digest of the point's scenario: a sweep started again in the same
folder (after a Ctrl-C, a crash, a lost worker) runs only the points it lacks.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import itertools
import json
import math
import os
import re
import signal
import sys
import tempfile
import time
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

    def at(self, v: float) -> str:
        """``key = value unit``, for a slice's title."""
        return f"{self.key} = {self.shown(v):g}{' ' + self.unit if self.unit else ''}"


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
    over = {k: round(v) if scen_mod.key_type(base, k) is int else v for k, v in values.items()}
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


_PREDICTED: dict[str, dict[str, Any]] = {}
"""The paper's laws' predictions by what they depend on: a map's fine grid spans a delay
axis in many more values than the whole samples they round to."""
_PREDICTED_MAX = 100_000


def predicted(s: Scenario) -> dict[str, Any]:
    """The paper's continuous verdict and the sampled-data one at a point (a user's law:
    its own theory's, as both, or None for neither when it gives none)."""
    from forcerig.controller.config import PAPER_LAWS
    from forcerig.controller.section5 import theory as tf
    from forcerig.rig.judging.claims import p_law_theory
    from forcerig.rig.judging.contact_theory import arm_radius, force_loop, gains

    if s.controller.law not in PAPER_LAWS:
        stable = p_law_theory(s).get("stable (law's theory)")
        return {"continuous": stable, "sampled": stable, "radius_force": math.nan,
                "radius_tracker": math.nan, "delay_samples": scen_mod.loop_delay_steps(s)}
    d = scen_mod.loop_delay_steps(s)
    # what the paper's laws' theories read of a scenario: the links only as whole samples
    key = json.dumps([msgspec.to_builtins(s.controller), msgspec.to_builtins(s.plant),
                      msgspec.to_builtins(s.environment), s.run.dt, d,
                      scen_mod.tracker_delay_steps(s)], sort_keys=True, default=str)
    if key not in _PREDICTED:
        if len(_PREDICTED) >= _PREDICTED_MAX:
            _PREDICTED.clear()
        loop = force_loop(s)
        g = gains(s)
        r_force = (tf.sampled_radius(loop, g, s.run.dt, d) if loop.rigid else arm_radius(s))
        r_track = _tracker_radius(s)
        _PREDICTED[key] = {"continuous": bool(tf.continuous_stable(loop, g)),
                           "sampled": bool(r_force < 1.0 and r_track < 1.0),
                           "radius_force": float(r_force), "radius_tracker": float(r_track),
                           "delay_samples": d}
    return dict(_PREDICTED[key])


# -- one point, in a child process ---------------------------------------------------
def run_point(s: Scenario, out: Path, transport: str = "inproc") -> dict[str, Any]:
    """Run one point (lockstep, on ``transport``) and classify it from its log."""
    from forcerig.rig.experiments.bisect import stability
    from forcerig.rig.launch.inproc import launch
    from forcerig.rig.launch.setup import Setup
    from forcerig.rig.metrics.analysis import ANALYSED, force_metrics, read_log

    r = launch(s, out, Setup(transport=transport), progress=False)
    if not r.ok:
        return {"ok": False, "error": r.failure, "log": str(out)}
    fm = force_metrics(read_log(out, ANALYSED), s)
    stable, label = stability(fm)
    return {"ok": True, "stable": stable, "label": label, "class": fm.cls,
            "mean_force": fm.mean_force_window, "swing": fm.swing_window,
            "contact_losses": fm.contact_losses, "log": str(out)}


def _point_main(argv: list[str]) -> int:
    """``python -m forcerig.rig.experiments.sweep point TRANSPORT KEPT_DIR CONFIG.json
    OUT.mcap [CONFIG.json OUT.mcap ...]``: one or more points, in order, each kept in
    KEPT_DIR as soon as it is measured (a chunk cut short keeps what it finished); JSON on
    stdout: ``{"ok": ..., "points": {name: result}}``, a point's name its config's stem."""
    transport, kept_dir = argv[0], Path(argv[1])
    results: dict[str, Any] = {}
    for cfg, out in zip(argv[2::2], argv[3::2], strict=True):
        s = scen_mod.from_json(Path(cfg).read_text())
        try:
            res = run_point(s, Path(out), transport)
        except RigError as e:
            res = {"ok": False, "error": str(e), "log": out}
        _keep(kept_dir / f"{Path(cfg).stem}.json", digest(s), res)
        results[Path(cfg).stem] = res
    print(json.dumps({"ok": all(r.get("ok") for r in results.values()), "points": results}))
    return 0


#: Points a child runs one after the other on the inproc transport, at most: each child
#: pays ~1 s of interpreter and imports (dartpy, Pinocchio, Zenoh's module), a quarter of
#: a 4 s point's run; a chunk shares it. The rig's points go one a child (its start-up is
#: its processes', not the child's).
CHUNK_MAX = 8


def chunked(names: list[str], workers: int, transport: str) -> list[list[str]]:
    """The points' names in the chunks a child each runs: one point a chunk on the rig;
    inproc, about four chunks a worker (so that the workers finish together), at most
    :data:`CHUNK_MAX` points each."""
    if transport != "inproc" or not names:
        return [[n] for n in names]
    size = max(1, min(CHUNK_MAX, math.ceil(len(names) / (4 * max(1, workers)))))
    return [names[i:i + size] for i in range(0, len(names), size)]


# -- the grid ------------------------------------------------------------------------
KEPT = "points"
"""The folder, under a sweep's out folder, of its points' results as each is measured."""


def digest(s: Scenario) -> str:
    """What a kept result was measured for: a digest of the point's whole scenario."""
    return hashlib.sha256(s.to_json().encode()).hexdigest()[:16]


def _kept(path: Path, want: str) -> dict[str, Any] | None:
    """A point's kept measurement, if it was made for this scenario, ran, and its log is
    there; else None (the point is run again)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    m = data.get("measured") if isinstance(data, dict) else None
    if data.get("config") != want or not isinstance(m, dict) or not m.get("ok"):
        return None
    return m if Path(str(m.get("log", ""))).is_file() else None


def _keep(path: Path, config: str, measured: dict[str, Any]) -> None:
    """Keep a point's measurement, whole or not at all (written aside, then renamed)."""
    part = path.with_name(path.name + ".part")
    part.write_text(json.dumps({"config": config, "measured": measured}, default=str))
    os.replace(part, path)


@dataclass
class Sweep:
    """A finished sweep: its axes and, per point, the measurement and the theory."""

    scen: Scenario
    axes: list[Axis]
    points: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    resumed: int = 0  # points whose measurement was kept from an earlier start

    def grid_index(self) -> dict[tuple[int, ...], dict[str, Any]]:
        """Points by their index on the grid."""
        return {tuple(p["index"]): p for p in self.points}

    def near_boundary(self) -> set[str]:
        """The names of the points with a grid neighbour (along any axis) that is
        predicted (sampled-data) otherwise."""
        idx = self.grid_index()
        near = set()
        for p in self.points:
            for dim, step in itertools.product(range(len(self.axes)), (-1, 1)):
                j = list(p["index"])
                j[dim] += step
                q = idx.get(tuple(j))
                if q is not None and q["predicted"]["sampled"] != p["predicted"]["sampled"]:
                    near.add(p["name"])
                    break
        return near

    def slices(self) -> list[tuple[dict[str, float], list[dict[str, Any]]]]:
        """The map's panels: for a cube, one per value of the third axis (that value and
        its points); else the whole grid as one."""
        if len(self.axes) < 3:
            return [({}, self.points)]
        third = self.axes[2]
        return [({third.key: v}, [p for p in self.points if p["index"][2] == k])
                for k, v in enumerate(third.values)]

    def accuracy(self, points: list[dict[str, Any]] | None = None) -> dict[str, Any]:
        """How many measured points (of ``points``, default all) each theory predicted
        right: all of them, those away from the sampled-data boundary, those next to it."""
        points = self.points if points is None else points
        done = [p for p in points if p["measured"].get("ok")]
        by_boundary = self.near_boundary()
        near = [p for p in done if p["name"] in by_boundary]
        away = [p for p in done if p["name"] not in by_boundary]

        def share(ps: list[dict[str, Any]], which: str) -> dict[str, Any]:
            ps = [p for p in ps if p["predicted"][which] is not None]  # a law with no theory
            right = sum(1 for p in ps if p["predicted"][which] == p["measured"]["stable"])
            return {"right": right, "of": len(ps),
                    "share": right / len(ps) if ps else math.nan}

        return {"sampled": share(done, "sampled"), "sampled_away": share(away, "sampled"),
                "sampled_near": share(near, "sampled"),
                "continuous": share(done, "continuous"),
                "failed_runs": len(points) - len(done)}


def run_sweep(base: Scenario, axes: list[Axis], outdir: Path, *, workers: int = 2,
              progress: bool = True, cluster: str = "local", scheduler: str = "",
              allow_remote: bool = False, fresh: bool = False,
              transport: str = "inproc") -> Sweep:
    """Run every point of the grid (lockstep, on ``transport``: by default inproc, each
    point's nodes stepped in one process, bit for bit what the rig records), ``workers``
    at a time.

    ``cluster``, ``scheduler``: the engine (:func:`rig.cluster.run_jobs`), a child
    process per point on this machine or a task per point on a Dask cluster; on Dask the
    points' configurations are written under ``outdir`` (which its workers must reach).
    A point whose result an earlier start kept in ``outdir/points`` (same scenario, its
    log there) is not run again, unless ``fresh``.
    """
    from tqdm import tqdm

    from forcerig.rig.launch.cluster import check_engine, run_jobs

    check_engine(cluster)
    base = scen_mod.with_overrides(base, {"run.clock": "lockstep"}, "sweep")
    if scheduler:
        outdir = outdir.absolute()  # a relative path means another folder on another host
    kept_dir = outdir / KEPT
    kept_dir.mkdir(parents=True, exist_ok=True)
    sw = Sweep(base, axes)
    jobs: dict[str, list[str]] = {}
    todo: list[str] = []
    digests: dict[str, str] = {}
    tmp = Path(tempfile.mkdtemp(prefix=".forcerig-sweep-" if cluster == "dask" else
                                "forcerig-sweep-", dir=outdir if cluster == "dask" else None))
    for index in itertools.product(*(range(len(a.values)) for a in axes)):
        values = {a.key: a.values[i] for a, i in zip(axes, index, strict=True)}
        s = point(base, values)
        name = "_".join(f"{i}" for i in index)
        digests[name] = digest(s)
        kept = None if fresh else _kept(kept_dir / f"{name}.json", digests[name])
        sw.points.append({"index": list(index), "values": values, "name": name,
                          "predicted": predicted(s), "measured": kept or {}})
        if kept:
            sw.resumed += 1
            continue
        (tmp / f"{name}.json").write_text(s.to_json())
        todo.append(name)
    members: dict[str, list[str]] = {}
    for chunk in chunked(todo, workers, transport):
        key = chunk[0] if len(chunk) == 1 else f"{chunk[0]}..{chunk[-1]}"
        members[key] = chunk
        jobs[key] = [sys.executable, "-m", "forcerig.rig.experiments.sweep", "point",
                     transport, str(kept_dir),
                     *(w for n in chunk for w in (str(tmp / f"{n}.json"),
                                                  str(outdir / f"{base.run.id}.{n}.mcap")))]
    by_name = {p["name"]: p for p in sw.points}
    bar = tqdm(total=len(sw.points), initial=sw.resumed, unit="run",
               desc=f"sweep {base.run.id}", disable=not progress)

    def done(key: str, got: dict[str, Any]) -> None:
        """A chunk's results, point by point: what its child measured, else what it kept
        before it failed, else the chunk's failure."""
        for name in members[key]:
            res = (got.get("points") or {}).get(name) or _kept(
                kept_dir / f"{name}.json", digests[name]) or {
                "ok": False, "error": got.get("error") or f"no result (exit "
                f"{got.get('returncode')})", "log": ""}
            by_name[name]["measured"] = res
            _keep(kept_dir / f"{name}.json", digests[name], res)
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
        "points": sw.points, "wall_s": sw.wall_s, "resumed": sw.resumed}, indent=1,
        default=str))
    return path


def read_json(path: Path) -> Sweep:
    """A sweep written by :func:`write_json` (``forcerig sweep --replot DIR``)."""
    if not path.is_file():
        raise RigError(f"no sweep results at {path} (run forcerig sweep first)")
    data = json.loads(path.read_text())
    scen = scen_mod.from_json(json.dumps(data["scenario"]))
    axes = [Axis(a["key"], tuple(a["values"]), a["unit"]) for a in data["axes"]]
    return Sweep(scen, axes, data["points"], data.get("wall_s", 0.0), data.get("resumed", 0))


COLUMNS = ("measured", "stable", "mean_force_N", "swing_N", "contact_losses",
           "predicted_sampled_stable", "predicted_continuous_stable", "radius_force",
           "radius_tracker", "loop_delay_samples", "near_boundary", "log")
"""The table's columns after the axes' values (CSV and Parquet alike)."""


def table_rows(sw: Sweep) -> list[dict[str, Any]]:
    """One row per point, typed (None where a failed run measured nothing): the axes'
    values, the measurement, both predictions, the log's path."""
    rows = []
    near = sw.near_boundary()
    for p in sw.points:
        m, pr = p["measured"], p["predicted"]
        rows.append({**{a.key: p["values"][a.key] for a in sw.axes},
                     "measured": m.get("label", "FAILED: " + str(m.get("error", ""))),
                     "stable": m.get("stable"), "mean_force_N": m.get("mean_force"),
                     "swing_N": m.get("swing"), "contact_losses": m.get("contact_losses"),
                     "predicted_sampled_stable": pr["sampled"],
                     "predicted_continuous_stable": pr["continuous"],
                     "radius_force": pr["radius_force"], "radius_tracker": pr["radius_tracker"],
                     "loop_delay_samples": pr["delay_samples"],
                     "near_boundary": p["name"] in near, "log": m.get("log", "")})
    return rows


def write_csv(sw: Sweep, path: Path) -> Path:
    """One row per point: the values, the measurement, both predictions."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([a.key for a in sw.axes] + list(COLUMNS))
        for row in table_rows(sw):
            w.writerow(f"{v:.6f}" if k.startswith("radius_") else "" if v is None else v
                       for k, v in row.items())
    return path


def write_parquet(sw: Sweep, path: Path) -> Path:
    """The CSV's rows as a typed Parquet table (pandas, polars, DuckDB read it as is)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"measured": pa.string(), "stable": pa.bool_(), "mean_force_N": pa.float64(),
             "swing_N": pa.float64(), "contact_losses": pa.int64(),
             "predicted_sampled_stable": pa.bool_(),
             "predicted_continuous_stable": pa.bool_(), "radius_force": pa.float64(),
             "radius_tracker": pa.float64(), "loop_delay_samples": pa.int64(),
             "near_boundary": pa.bool_(), "log": pa.string()}
    schema = pa.schema([(a.key, pa.float64()) for a in sw.axes]
                       + [(c, types[c]) for c in COLUMNS])
    pq.write_table(pa.Table.from_pylist(table_rows(sw), schema=schema), path)
    return path


MARKERS = {"converged": ("o", "C2"), "oscillating, decaying": ("o", "C8"),
           "oscillating, persisting": ("s", "C1"), "bouncing": ("^", "C4"),
           "diverging": ("X", "C3")}
THEORIES = (("sampled", "-", "k", 2.4, "sampled-data theory (rig timing)"),
            ("continuous", "--", "C0", 1.4, "paper (continuous-time)"))


def _boundary_fields(sw: Sweep, fixed: dict[str, float], n: int
                     ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Both theories' verdicts on a fine n x n grid spanning the first two axes, the
    others held at ``fixed`` (for their contours): one prediction a grid point."""
    ax, ay = sw.axes[0], sw.axes[1]
    xs = np.linspace(ax.values[0], ax.values[-1], n)
    ys = np.linspace(ay.values[0], ay.values[-1], n)
    z = {which: np.full((n, n), math.nan) for which, *_ in THEORIES}
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            try:
                pr = predicted(point(sw.scen, {**fixed, ax.key: x, ay.key: y}))
            except ConfigError:
                continue
            for which in z:
                z[which][j, i] = float(pr[which]) if pr[which] is not None else math.nan
    return xs, ys, z


def _score(acc: dict[str, Any], which: str) -> str:
    a = acc[which]
    return f"{a['right']}/{a['of']}"


def _draw_slice(ax: Any, sw: Sweep, fixed: dict[str, float], pts: list[dict[str, Any]],
                fine: int, legend: dict[str, Any]) -> None:
    """One panel: the measured classes as markers, the two theories as boundaries; what
    it drew goes into ``legend`` (label -> a handle), once for all the panels."""
    from matplotlib.lines import Line2D

    ax_x = sw.axes[0]
    two = len(sw.axes) >= 2
    for p in pts:
        m = p["measured"]
        label = m.get("label", "run failed")
        marker, color = MARKERS.get(label, ("x", "k"))
        x = ax_x.shown(p["values"][ax_x.key])
        y = sw.axes[1].shown(p["values"][sw.axes[1].key]) if two else 0.0
        wrong = m.get("ok") and p["predicted"]["sampled"] != m["stable"]
        ax.scatter([x], [y], marker=marker, c=color, s=70,
                   edgecolors="k" if wrong else "none", linewidths=1.5, zorder=3)
        legend.setdefault(label, Line2D([], [], marker=marker, color=color, ls="",
                                        markersize=8))
    if two and all(len(a.values) > 1 for a in sw.axes[:2]):  # else nothing to span
        ay = sw.axes[1]
        xs, ys, z = _boundary_fields(sw, fixed, fine)
        for which, style, color, width, name in THEORIES:
            drawn = np.nanmin(z[which]) < 0.5 < np.nanmax(z[which])
            if drawn:
                ax.contour(ax_x.shown(xs), ay.shown(ys), z[which], levels=[0.5],
                           colors=color, linestyles=style, linewidths=width, zorder=2)
            key = f"{name} boundary" if drawn else f"{name}: no boundary here"
            legend.setdefault(key, Line2D([], [], color=color, ls=style, lw=width))
    for axis, set_lim in ((sw.axes[0], ax.set_xlim), (sw.axes[1] if two else None, ax.set_ylim)):
        if axis is not None:  # room around the outer points (contour draws tight)
            lo, hi = axis.shown(axis.values[0]), axis.shown(axis.values[-1])
            pad = 0.06 * (hi - lo or 1.0)
            set_lim(lo - pad, hi + pad)


def plot_map(sw: Sweep, path: Path) -> Path:
    """The stability map: measured classes as markers, the two theories as boundaries;
    a cube's map is a row of slices, one per value of its third axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sw.slices()
    n = len(panels)
    fig, axs = plt.subplots(1, n, figsize=(10, 6) if n == 1 else (3.6 * n + 2.6, 4.6),
                            sharex=True, sharey=True, squeeze=False)
    legend: dict[str, Any] = {}
    acc = sw.accuracy()
    for ax, (fixed, pts) in zip(axs[0], panels, strict=True):
        _draw_slice(ax, sw, fixed, pts, 41 if n == 1 else 25, legend)
        ax.set_xlabel(sw.axes[0].label)
        if fixed:
            third = sw.axes[2]
            a = sw.accuracy(pts)
            ax.set_title(f"{third.at(fixed[third.key])}\n"
                         f"right {_score(a, 'sampled')}: {_score(a, 'sampled_away')} away, "
                         f"{_score(a, 'sampled_near')} near", fontsize=9)
    if len(sw.axes) >= 2:
        axs[0][0].set_ylabel(sw.axes[1].label)
    head = f"{sw.scen.run.id}: {sw.scen.controller.law}, lockstep, {len(sw.points)} runs"
    score = (f"sampled-data theory right at {_score(acc, 'sampled')} points: "
             f"{_score(acc, 'sampled_away')} away from its boundary, "
             f"{_score(acc, 'sampled_near')} next to it (ringed: predicted wrong)")
    if n == 1:
        axs[0][0].set_title(f"{head}\n{score}", fontsize=9)
    else:
        fig.suptitle(f"{head}\n{score}", fontsize=10)
    axs[0][-1].legend(list(legend.values()), list(legend), fontsize=8, loc="upper left",
                      bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary(sw: Sweep) -> str:
    """The terminal report."""
    acc = sw.accuracy()
    a, b, c, near = acc["sampled"], acc["sampled_away"], acc["continuous"], acc["sampled_near"]
    lines = [f"{sw.scen.run.id}: {len(sw.points)} runs in {sw.wall_s:.0f} s"
             + (f" ({sw.resumed} of them kept from an earlier start)" if sw.resumed else "")]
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
                 f"({100 * b['share']:.0f}%), next to it {near['right']} of {near['of']}")
    if len(sw.axes) == 3:
        third = sw.axes[2]
        for fixed, pts in sw.slices():
            s = sw.accuracy(pts)
            lines.append(f"  at {third.at(fixed[third.key])}: "
                         f"right at {_score(s, 'sampled')}, away {_score(s, 'sampled_away')}, "
                         f"near {_score(s, 'sampled_near')}")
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
    if len(args) >= 5 and args[0] == "point" and len(args) % 2 == 1:
        return _point_main(args[1:])
    argparse.ArgumentParser(prog="python -m forcerig.rig.experiments.sweep").error(
        "usage: python -m forcerig.rig.experiments.sweep point zenoh|inproc KEPT_DIR "
        "CONFIG.json OUT.mcap [CONFIG.json OUT.mcap ...] (use forcerig sweep)")
    return 2


if __name__ == "__main__":
    sys.exit(main())
