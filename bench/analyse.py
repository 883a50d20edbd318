#!/usr/bin/env python3
"""Time and peak memory of ``forcerig analyse LOG --json``, against a baseline, and
whether the two say the same to the last digit.

    bench/analyse.py LOG [LOG ...] [--base DIR] [--repeat 3]

Each log is analysed ``--repeat`` times by this checkout and, with ``--base DIR`` (a
folder put first on PYTHONPATH that holds another checkout's ``forcerig`` package), by
that one, alternating. The package's subpackages keep their folders at the top of the
repository, so ``DIR/forcerig`` is made of links into a ``git worktree`` of the older
commit, as pyproject.toml maps them::

    git worktree add /tmp/base OLD && mkdir -p /tmp/pp/forcerig && cd /tmp/pp/forcerig
    ln -s /tmp/base/forcerig/*.py . && for d in plant controller sensor bus rig scenarios
    do ln -s /tmp/base/$d $d; done

It prints the medians of wall time and peak RSS (the child's own, from
``wait4``) and their ratios, and whether the JSON outputs are identical. Run it on an
idle machine: the figures are the machine's.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def run_once(log: Path, pythonpath: str | None) -> tuple[float, float, bytes]:
    """(wall s, peak RSS MB, stdout) of one ``forcerig analyse LOG --json``."""
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "forcerig.rig.cli", "analyse", str(log),
                          "--json"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         env=env, cwd="/")
    out = p.stdout.read() if p.stdout else b""
    _pid, status, usage = os.wait4(p.pid, 0)
    wall = time.monotonic() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode not in (0, 1):
        raise SystemExit(f"forcerig analyse {log} exited {p.returncode}")
    return wall, usage.ru_maxrss / 1024, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--base", help="PYTHONPATH of the baseline's forcerig")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    same_all = True
    print(f"{'log':40s} {'MB':>8s} {'wall s':>8s}" + (
        f" {'base MB':>8s} {'base s':>8s} {'MB x':>6s} {'s x':>6s} same" if args.base else ""))
    for log in args.logs:
        new: list[tuple[float, float]] = []
        old: list[tuple[float, float]] = []
        outs: set[bytes] = set()
        base_outs: set[bytes] = set()
        for _ in range(args.repeat):
            w, m, o = run_once(log, None)
            new.append((w, m))
            outs.add(o)
            if args.base:
                w, m, o = run_once(log, args.base)
                old.append((w, m))
                base_outs.add(o)
        nw, nm = (statistics.median(x[i] for x in new) for i in (0, 1))
        line = f"{log.name:40s} {nm:8.0f} {nw:8.2f}"
        if args.base:
            ow, om = (statistics.median(x[i] for x in old) for i in (0, 1))
            same = len(outs) == 1 and outs == base_outs
            same_all &= same
            line += f" {om:8.0f} {ow:8.2f} {nm / om:6.2f} {nw / ow:6.2f} {'yes' if same else 'NO'}"
        print(line, flush=True)
    if args.base:
        print("every output identical to the baseline's" if same_all
              else "SOME OUTPUTS DIFFER from the baseline's")
    return 0 if same_all else 1


if __name__ == "__main__":
    sys.exit(main())
