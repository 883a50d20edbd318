"""What one replay of a run's timing costs (``rig.judging.timing.replay``), per model.

Each model of the rows -- the 1-D force loop on a rigid surface (the demo), the whole arm
in contact on a spring one (V-2), the position tracker (III-1) -- is replayed over a
run's length of steps with a jittered timing sequence (the state 1-4 samples old, as a
busy machine gives), ``--repeat`` times; the median and the worst are printed, with the
cost of building the model once beside them. The target: at most 50 ms a replay.

    .venv/bin/python bench/replay.py [--steps 3000] [--repeat 7]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from forcerig.rig import scenario
from forcerig.rig.judging import timing

MODELS = (("1-D force loop (demo, rigid)", "demo", {}),
          ("whole arm in contact (V-2)", "V-2", {}),
          ("position tracker (III-1)", "III-1", {}))


def jittered(steps: int, seed: int = 1) -> timing.Sequence:
    """A sequence whose applied command is 1-4 samples old, its F/T sample one older."""
    rng = np.random.default_rng(seed)
    ages = rng.choice([1, 1, 1, 2, 2, 3, 4], size=steps)
    k = np.arange(steps)
    applied = np.maximum.accumulate(np.maximum(k - ages, -1))
    cmd = np.arange(steps)
    return timing.Sequence(applied, np.zeros(steps, bool), cmd, np.maximum(cmd - 1, -1),
                           np.ones(steps, bool))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=3000, help="plant steps a replay (3000)")
    p.add_argument("--repeat", type=int, default=7, help="replays a model (7)")
    args = p.parse_args()
    seq = jittered(args.steps)
    for name, row, over in MODELS:
        t0 = time.perf_counter()
        loop = timing.loop_of(scenario.load(row, over))
        build_ms = 1e3 * (time.perf_counter() - t0)
        assert loop is not None
        P = np.ones((args.steps + 1, loop.size))  # an error in every state before it begins
        costs = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            timing.replay(loop, seq, P, 0)
            costs.append(1e3 * (time.perf_counter() - t0))
        r = timing.replay(loop, seq, P, 0)
        print(f"{name:32s} replay median {statistics.median(costs):.1f} ms, max "
              f"{max(costs):.1f} ms over {args.steps} steps ({args.repeat} replays; model "
              f"built in {build_ms:.0f} ms); |z| {r.radius:.4f} {r.cls}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
