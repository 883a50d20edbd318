"""Run ``forcerig demo`` N times and count how often it gives the paper's three verdicts.

The headline of the rig is a realtime demo on whatever machine a user has; one good run
proves little. This runs it N times in a row and counts the runs that reproduced all
three verdicts, the runs whose timing was not met (``forcerig demo`` says which run and
why, by reason: (a) the theory at the run's timing is not the claim, (b) not a realtime
run, (c) the watchdog), and the runs that disagreed -- a wrong verdict. Each run's late
steps and the theory replayed at its timing are printed, and the host's steal over all.
``--load`` keeps one core busy with ``stress-ng --cpu 1`` meanwhile; ``--no-fifo`` (or
``--as-user``) runs each demo with exactly a plain user's scheduling privileges (no
CAP_SYS_NICE, RLIMIT_RTPRIO 0: ``realtime.as_plain_user``), so the rig asks for SCHED_FIFO
as always, is refused, and takes what a plain user gets. ``--hosts`` alternates loopback
demos and demos across network hosts (``--hosts netns``, root), N of each, so that the
two meet the same machine.
Everything it starts is its own child and is stopped by PID.

    .venv/bin/python bench/demo_repeat.py N [--load] [--no-fifo] [--hosts] [--out runs/repeat]
        [--set run.duration=2 ...]

``--set`` is handed to each ``forcerig demo`` (shorter demos: ``--set run.duration=2``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realtime import ROOT, as_plain_user, busy_core

from forcerig.rig.launch.machine import CpuTimes, HostWindow, read_stat


def one(i: int, out: Path, no_fifo: bool, hosts: bool = False,
        sets: tuple[str, ...] = ()) -> tuple[str, str]:
    """One demo: (outcome, the lines worth keeping). Outcome: reproduced / timing / disagrees
    / failed. ``sets``: ``forcerig demo --set`` overrides (``run.duration=2``)."""
    cmd = [sys.executable, "-m", "forcerig.rig.cli", "demo", "--out", str(out / f"demo{i}"),
           "--no-progress", "--json"]
    for kv in sets:
        cmd += ["--set", kv]
    if hosts:
        cmd += ["--hosts", "netns"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                       preexec_fn=as_plain_user if no_fifo else None)
    try:
        res = json.loads(p.stdout)
    except ValueError:
        return "failed", (p.stdout + p.stderr)[-600:]
    rows = res["rows"]
    if res["failed"] or len(rows) != 3:
        return "failed", "; ".join(res["failed"]) or f"{len(rows)} runs judged"
    notes = "; ".join(f"{r['variant']}: {r['measured']} (replayed {r['sampled']} |z| "
                      f"{r['radius']:.3f}), {r['overruns']} late, {r['clock_slips']} slips, "
                      f"loop delay p50 {r['delay_p50']:g} p99 {r['delay_p99']:g} "
                      f"max {r['delay_max']}"
                      + (f" [timing not met: {r['timing']}]" if r["timing"] else "")
                      for r in rows)
    if any(r["timing"] for r in rows):
        why = sorted({part[:3] for r in rows for part in r["timing"].split("; ")})
        return "timing " + "".join(why), notes
    return ("reproduced" if all(r["ok"] for r in rows) else "disagrees"), notes


def overruns(notes: str) -> list[int]:
    """The late steps each run of a demo had (its notes)."""
    import re

    return [int(n) for n in re.findall(r"(\d+) late, ", notes)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("n", type=int, help="how many demos to run")
    p.add_argument("--load", action="store_true", help="keep one core busy (stress-ng)")
    p.add_argument("--no-fifo", "--as-user", action="store_true",
                   help="a plain user's privileges: each demo without CAP_SYS_NICE and with "
                   "RLIMIT_RTPRIO 0, so SCHED_FIFO is refused and the rig falls back as a "
                   "plain user's does")
    p.add_argument("--hosts", action="store_true",
                   help="alternate loopback and --hosts netns demos (N of each; root)")
    p.add_argument("--out", default="runs/repeat", help="folder for the demos' logs")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   dest="sets", help="passed to forcerig demo (repeatable), e.g. "
                   "run.duration=2 for short demos")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    kinds = ("loopback", "hosts") if args.hosts else ("loopback",)
    tally: dict[str, Counter[str]] = {k: Counter() for k in kinds}
    late: list[int] = []
    t0 = time.monotonic()
    cpu0 = CpuTimes.parse(read_stat())
    with busy_core(args.load):
        for i in range(args.n):
            for kind in kinds:
                outcome, notes = one(i if kind == "loopback" else 1000 + i, out,
                                     args.no_fifo, kind == "hosts", tuple(args.sets))
                tally[kind][outcome.split()[0]] += 1
                tally[kind][outcome] += outcome.startswith("timing ")
                late += overruns(notes)
                print(f"[{i + 1}/{args.n} {kind}] {outcome:10s} {notes}", flush=True)
    host = HostWindow.between(cpu0, CpuTimes.parse(read_stat()), time.monotonic() - t0,
                              os.cpu_count() or 1)
    cond = ", ".join(w for w, on in (("one core busy", args.load),
                                     ("a plain user's privileges", args.no_fifo))
                     if on) or "idle machine"
    for kind, t in tally.items():
        reasons = ", ".join(f"{k.split()[1]} {v}" for k, v in sorted(t.items())
                            if k.startswith("timing ")) or "none"
        print(f"\n{kind}: {t['reproduced']} of {args.n} demos gave the three verdicts ({cond}; "
              f"{time.monotonic() - t0:.0f} s in all); timing not met {t['timing']} (by reason: "
              f"{reasons}), disagreed {t['disagrees']}, failed {t['failed']}")
    if late:
        print(f"late steps a run: median {sorted(late)[len(late) // 2]}, max {max(late)} "
              f"(the old envelope allowed 3 in 3001); host steal {host.steal_share:.2%} of "
              f"CPU time over the demos")
    return 0 if all(t["reproduced"] == args.n for t in tally.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
