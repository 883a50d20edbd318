"""What starting the nodes costs: a command with its nodes forked from the warmed fork
server against the same command with each node a fresh interpreter (``FORCERIG_FORKSERVER=0``).

    .venv/bin/python bench/node_start.py [--repeat 5] [-- forcerig ARGS...]

The command (default: the lockstep demo, 0.5 s a run, its three runs in one process) runs
``--repeat`` times each way, alternating, from a temporary folder. Printed per way: the
median wall time, the median CPU of the command and all its processes (user + system,
from the kernel's accounting of reaped children), and the median time from the command's
start to its first ``all nodes ready``; then the ratios, fork server over fresh
interpreters, measured in this same run.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["demo", "--clock", "lockstep", "--set", "run.duration=0.5", "--no-progress"]
READY = "all nodes ready"


def once(args: list[str], server: bool, out: Path) -> tuple[float, float, float]:
    """(wall s, CPU s, s to the first READY) of one command."""
    env = dict(os.environ, FORCERIG_FORKSERVER="1" if server else "0")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "forcerig.rig.cli", *args, "--out", str(out)],
                         cwd=out.parent, env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    ready: float | None = None
    assert p.stderr is not None
    for line in p.stderr:
        if READY in line and ready is None:
            ready = time.monotonic() - t0
    code = p.wait()
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if code not in (0, 1):  # 1: a verdict not reproduced is the machine's, not a failure
        raise SystemExit(f"node_start: forcerig {' '.join(args)} exited {code}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, float("nan") if ready is None else ready


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs each way (default 5)")
    ap.add_argument("command", nargs="*", help="forcerig's arguments (after --; default: "
                    f"{' '.join(DEFAULT)})")
    args = ap.parse_args(argv)
    cmd = args.command or DEFAULT
    got: dict[bool, list[tuple[float, float, float]]] = {True: [], False: []}
    with tempfile.TemporaryDirectory(prefix="node-start-") as tmp:
        for i in range(args.repeat):
            for server in (True, False):
                got[server].append(once(cmd, server, Path(tmp) / f"run{i}-{int(server)}"))
                w, c, r = got[server][-1]
                print(f"[{i + 1}/{args.repeat} {'fork server' if server else 'fresh'}] "
                      f"wall {w:.2f} s, CPU {c:.2f} s, first ready at {r:.2f} s",
                      file=sys.stderr)
    med = {k: [statistics.median(x[j] for x in v) for j in range(3)] for k, v in got.items()}
    print(f"command: forcerig {' '.join(cmd)} ({args.repeat} each way, medians)")
    for server, name in ((True, "fork server"), (False, "fresh interpreters")):
        w, c, r = med[server]
        print(f"{name}: wall {w:.2f} s, CPU {c:.2f} s, first nodes ready {r:.2f} s")
    (w1, c1, r1), (w0, c0, r0) = med[True], med[False]
    print(f"fork server / fresh: wall {w1 / w0:.2f}, CPU {c1 / c0:.2f}, first ready "
          f"{r1 / r0:.2f}; saved {w0 - w1:.2f} s wall and {c0 - c1:.2f} s CPU a command")
    return 0


if __name__ == "__main__":
    sys.exit(main())
