"""Benchmark: a lockstep run on the inproc transport against the nodes' own work per step.

Alternates, ``--rounds`` times, in this one process:

- the nodes' own work per plant step, hot: ``bench/steps.py``'s chain (the plant's, the
  sensor's and the controller's step back to back, on fake runtimes, no log), the sum of
  the three medians;
- an inproc run of the same scenario (``rig.launch.inproc.InprocRun``: the same steps,
  through the receiving ends, the CAN frames and the recorder), its stepping loop timed
  alone (no set-up, no closing of the log).

It prints each round and the medians: steps/s of the inproc run, the rate the nodes' work
alone would give, and their ratio (issue 32's target: 5,000 steps/s, else at least 0.8x of
the nodes' own work). The machine's speed moves within minutes: the ratio of one round,
both measured within seconds, is the figure; the medians are over rounds.

    .venv/bin/python bench/inproc.py [--rounds 5] [--scenario III-1] [--steps 3000]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Python puts a script's folder first on sys.path, and bench/foxglove.py is not Foxglove's
# package (which the recorder imports): bench/ off the path, bench/steps.py by its path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]
_spec = importlib.util.spec_from_file_location("steps_bench", ROOT / "bench" / "steps.py")
assert _spec is not None and _spec.loader is not None
steps_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(steps_bench)


def inproc_rate(scenario: str, n: int, out: Path) -> tuple[float, bool]:
    """Steps per second of one inproc run's stepping loop, and whether it ran to its end."""
    from forcerig.rig import scenario as scen_mod
    from forcerig.rig.launch.inproc import InprocRun

    scen = scen_mod.load(scenario, {"run.clock": "lockstep", "run.duration": n * 1e-3,
                                    "bisect.key": ""})
    if scen.variants:
        scen = scen_mod.variant(scen, next(iter(scen.variants)))
    run = InprocRun(scen, out, progress=False)
    res = run.run()
    return run.steps / run.loop_s, res.ok


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=5, help="alternated rounds (default 5)")
    p.add_argument("--scenario", default="III-1", help="scenario (its first variant)")
    p.add_argument("--steps", type=int, default=3000, help="plant steps per run")
    args = p.parse_args()
    path = args.scenario if args.scenario.endswith(".toml") else str(
        ROOT / "scenarios" / f"{args.scenario}.toml")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.rounds):
            work = steps_bench.measure(args.steps, path, 0.0)
            per_step = sum(statistics.median(v) for v in work.values())  # us
            rate, ok = inproc_rate(path, args.steps, Path(tmp) / f"r{i}.mcap")
            nodes = 1e6 / per_step
            rows.append((rate, nodes, rate / nodes))
            print(f"round {i + 1}: inproc {rate:7.0f} steps/s ({1e6 / rate:5.0f} us a step"
                  f"{'' if ok else ', RUN FAILED'}); the nodes' own work {per_step:5.0f} us "
                  f"a step ({nodes:.0f} steps/s): {rate / nodes:.2f}x", flush=True)
    med = [statistics.median(r[j] for r in rows) for j in range(3)]
    print(f"\nmedian of {len(rows)}: inproc {med[0]:.0f} steps/s, the nodes' own work "
          f"{med[1]:.0f} steps/s, ratio {med[2]:.2f}x (target: 5000 steps/s, else >= 0.80x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
