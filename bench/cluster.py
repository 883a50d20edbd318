"""What ``--cluster dask`` costs: the same small sweep on the local pool and on the
embedded Dask cluster, and the fixed cost of each engine on jobs that do nothing.

Two measurements, each engine ``--repeat`` times (interleaved, so that a change of the
machine's load falls on both), medians printed:

- the sweep: ``run_sweep`` of ``sweep-direct`` on a 2 x 2 grid (K_F 0.5, 1.5 x command
  delay 0, 2 ms; lockstep, ``run.duration`` 1 s), ``--workers`` at a time, wall time of
  the whole call (the embedded cluster's start and close included; no map drawn);
  ``--grid 2x1`` (K_F alone) and ``--duration`` make it smaller (the test suite's
  ``--repeat 1 --jobs 2 --grid 2x1 --duration 0.2``: ~20 s);
- the overhead: ``--jobs`` children that print ``{}`` and exit, through ``run_many`` and
  ``run_many_dask``: what each engine adds to a job beyond the job itself.

Every process is the engines' own children, stopped by them. Run lockstep only, niced:

    nice -n 10 .venv/bin/python bench/cluster.py [--repeat 3] [--workers 2] [--jobs 8]
        [--grid 2x2] [--duration 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from forcerig.rig import scenario as scen_mod
from forcerig.rig.experiments.sweep import parse_vary, run_sweep
from forcerig.rig.launch.cluster import run_many_dask
from forcerig.rig.launch.pool import run_many

#: the grids ``--grid`` names: the axes' ``--vary`` specs
GRIDS = {"2x2": ("controller.k_f=0.5,1.5", "link.command.delay=0,2ms"),
         "2x1": ("controller.k_f=0.5,1.5",)}


def sweep_once(engine: str, workers: int, duration: float = 1.0, grid: str = "2x2") -> float:
    """Wall time of one small sweep on ``engine`` (local | dask), seconds: ``grid``'s
    points (:data:`GRIDS`), each a lockstep run of ``duration`` s."""
    base = scen_mod.load("sweep-direct", {"run.duration": duration})
    axes = [parse_vary(spec, base) for spec in GRIDS[grid]]
    with tempfile.TemporaryDirectory(prefix="forcerig-bench-") as out:
        t0 = time.monotonic()
        sw = run_sweep(base, axes, Path(out), workers=workers, progress=False, cluster=engine)
        wall = time.monotonic() - t0
    failed = sw.accuracy()["failed_runs"]
    if failed:
        raise SystemExit(f"{engine}: {failed} point(s) failed; the timing would mean nothing")
    return wall


def overhead_once(engine: str, workers: int, n: int) -> float:
    """Wall time of ``n`` jobs that do nothing, on ``engine``, seconds."""
    jobs = {f"j{i}": [sys.executable, "-c", "print('{}')"] for i in range(n)}
    t0 = time.monotonic()
    res = (run_many(jobs, workers) if engine == "local"
           else run_many_dask(jobs, workers=workers))
    wall = time.monotonic() - t0
    if sorted(res) != sorted(jobs) or any(r["returncode"] != 0 for r in res.values()):
        raise SystemExit(f"{engine}: a no-op job failed")
    return wall


def main() -> int:
    """Measure and print the medians."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=8)
    ap.add_argument("--duration", type=float, default=1.0,
                    help="run.duration of each point, s (default 1)")
    ap.add_argument("--grid", choices=sorted(GRIDS), default="2x2",
                    help="2x2: K_F x command delay (default); 2x1: K_F alone")
    args = ap.parse_args()
    sweeps: dict[str, list[float]] = {"local": [], "dask": []}
    noops: dict[str, list[float]] = {"local": [], "dask": []}
    for i in range(args.repeat):
        for engine in ("local", "dask"):
            noops[engine].append(overhead_once(engine, args.workers, args.jobs))
            sweeps[engine].append(sweep_once(engine, args.workers, args.duration, args.grid))
            print(f"[{i + 1}/{args.repeat}] {engine:5s} sweep {sweeps[engine][-1]:6.1f} s, "
                  f"{args.jobs} no-op jobs {noops[engine][-1]:5.2f} s", file=sys.stderr)
    med = {k: statistics.median(v) for k, v in sweeps.items()}
    nop = {k: statistics.median(v) for k, v in noops.items()}
    print(f"medians of {args.repeat}, {args.workers} workers:")
    print(f"  sweep-direct {args.grid} (lockstep, {args.duration:g} s runs): local pool "
          f"{med['local']:.1f} s, "
          f"embedded dask {med['dask']:.1f} s ({med['dask'] - med['local']:+.1f} s, "
          f"{100 * (med['dask'] / med['local'] - 1):+.0f}%)")
    print(f"  {args.jobs} no-op jobs: local pool {nop['local']:.2f} s, embedded dask "
          f"{nop['dask']:.2f} s ({nop['dask'] - nop['local']:+.2f} s: the cluster's start "
          "and close, and each task's round trip)")
    print("  each run:", {k: [round(x, 1) for x in v] for k, v in sweeps.items()})
    return 0


if __name__ == "__main__":  # the embedded cluster's workers are spawned: they import this
    sys.exit(main())
