"""A ``--link`` delay is the delay it adds: the state link held at the plant's egress.

Runs the same realtime experiment (``sweep-direct``: direct force feedback (5.20) pressing
the table) in pairs, once as it is and once with ``--link state.delay=DELAYms``, and prints
for each pair, and the medians over the pairs:

- the loop delay's histogram of both runs (the age of the state behind each applied
  command, in samples);
- the share of commands whose loop delay is the undelayed run's plus exactly DELAY / dt
  samples: the overlap of the delayed run's histogram, shifted back, with the other's
  (the target: at least 99%);
- what the held states were late by when the plant sent them (p50 / p99 / max; the
  target: p99 within 50 us), and what its sleeps for them overslept by;
- the state's flight, sent -> arrived at the controller (p50), which the delay is now in;
- the rig's cores in both (the spin that meets a due time costs the plant some).

Each run is a child of this script and is stopped by PID.

    .venv/bin/python bench/egress.py [--pairs 3] [--delay-ms 2] [--seconds 2.5]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realtime import ROOT

from forcerig.rig.metrics.analysis import latency, loop_delays, read_log


def run(out: Path, delay: str | None, seconds: float) -> Path:
    """One realtime run of sweep-direct (the state link delayed by ``delay``); its log."""
    cmd = [sys.executable, "-m", "forcerig.rig.cli", "run", "sweep-direct", "--clock",
           "realtime", "--no-progress", "--out", str(out), "--set", f"run.duration={seconds}"]
    if delay:
        cmd += ["--link", f"state.delay={delay}"]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True)
    try:
        _, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    if not out.is_file():
        raise SystemExit(f"the run left no log ({out}): {err[-400:]}")
    return out


def hist(delays: np.ndarray) -> dict[int, int]:
    """{samples: commands}."""
    return {int(k): int(v) for k, v in zip(*np.unique(delays, return_counts=True),
                                           strict=True)}


def overlap(base: dict[int, int], delayed: dict[int, int], shift: int) -> float:
    """The share of commands whose delay is the undelayed run's plus exactly ``shift``:
    the overlap of the two histograms (as shares), the delayed one shifted back."""
    nb, nd = sum(base.values()), sum(delayed.values())
    return sum(min(base.get(k, 0) / nb, delayed.get(k + shift, 0) / nd) for k in base)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=3, help="pairs of runs (3)")
    p.add_argument("--delay-ms", type=float, default=2.0, help="the state link's delay, ms (2)")
    p.add_argument("--seconds", type=float, default=2.5, help="each run's length (2.5 s)")
    args = p.parse_args()
    d_s, delay = args.delay_ms / 1e3, f"{args.delay_ms:g}ms"
    tmp = Path(tempfile.mkdtemp(prefix="egress-"))
    shares, p99s, cores = [], [], ([], [])
    for i in range(args.pairs):
        base = read_log(run(tmp / f"base{i}.mcap", None, args.seconds))
        late = read_log(run(tmp / f"delayed{i}.mcap", delay, args.seconds))
        dt = base.scenario.run.dt
        shift = round(d_s / dt)
        hb, hd = hist(loop_delays(base)[1]), hist(loop_delays(late)[1])
        share = overlap(hb, hd, shift)
        v = late.stats()["plant"].values
        flight = latency(late)["plant->controller (state)"]
        for j, log in enumerate((base, late)):
            cores[j].append(float(log.metadata.get("host", {}).get("rig_cores", "nan")))
        shares.append(share)
        p99s.append(v.get("state_release_late_p99_us", float("nan")))
        print(f"pair {i + 1}: loop delay without {hb}, with {delay} {hd}; "
              f"{share:.2%} of commands {shift} samples later; held states sent late by "
              f"p50 {v.get('state_release_late_p50_us', float('nan')):.1f} / p99 "
              f"{p99s[-1]:.1f} / max {v.get('state_release_late_max_us', float('nan')):.0f} "
              f"us (its sleeps overslept p50 {v.get('egress_overslept_p50_us', 0):.0f}, p99 "
              f"{v.get('egress_overslept_p99_us', 0):.0f} us); state in flight p50 "
              f"{flight.p50_us:.0f} us; rig {cores[0][-1]:.2f} -> {cores[1][-1]:.2f} cores",
              flush=True)
    print(f"median over {args.pairs} pairs: {statistics.median(shares):.2%} of commands "
          f"{delay} = {shift} samples later (target >= 99%); held states sent late by "
          f"p99 {statistics.median(p99s):.1f} us (target <= 50); rig "
          f"{statistics.median(cores[0]):.2f} -> {statistics.median(cores[1]):.2f} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
