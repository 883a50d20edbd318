#!/usr/bin/env python3
"""The memory of a long ``forcerig run``: the orchestrator's resident size while it
records, and its peak after (the log read, analysed and plotted, the view's copy).

    bench/run_memory.py [ROW] [--minutes 20] [--clock realtime] [--out LOG]

It starts ``forcerig run ROW --clock CLOCK --set run.duration=60*MINUTES --out LOG``,
samples the orchestrator's VmRSS every second (``/proc/PID/status``), and prints the
peak while the run recorded (until the run said it ran to its end), the peak of the
whole command (``wait4``'s ru_maxrss, the orchestrator's own: its nodes are smaller),
the log's size and the wall time, with a line of the RSS every 10% of the run. The
command's own verdict lines are kept in ``LOG.out``. A 20-minute run takes ~25 min of
this machine's two cores: run nothing else beside it.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path


def rss_mb(pid: int) -> float | None:
    """The process's resident size now, MB (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("row", nargs="?", default="III-1")
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--clock", default="realtime", choices=("realtime", "lockstep"))
    ap.add_argument("--out", type=Path, default=Path("runs/run_memory.mcap"))
    args = ap.parse_args()
    duration = 60 * args.minutes
    cmd = [sys.executable, "-m", "forcerig.rig.cli", "run", args.row, "--clock", args.clock,
           "--set", f"run.duration={duration:g}", "--out", str(args.out)]
    print("$ forcerig", " ".join(cmd[3:]), flush=True)
    t0 = time.monotonic()
    out_path = args.out.with_suffix(".out")
    #: when the progress bar reached its total (the recording's end), and when the run
    #: said the view's copy was made (the analysis follows)
    marks: dict[str, float] = {}
    with out_path.open("w") as out:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

        def follow() -> None:
            assert p.stdout is not None
            for chunk in iter(lambda: p.stdout.read(256), ""):  # type: ignore[union-attr]
                out.write(chunk)
                now = time.monotonic() - t0
                for bar in re.findall(r"(\d+)/(\d+) \[", chunk):  # tqdm's "n/total ["
                    if bar[0] == bar[1] and int(bar[0]) > 0:
                        marks.setdefault("recorded", now)
                if "view added to the log" in chunk:
                    marks.setdefault("view", now)

        reader = threading.Thread(target=follow, daemon=True)
        reader.start()
        samples: list[tuple[float, float]] = []
        next_say = 0.0
        while True:
            pid, status, usage = os.wait4(p.pid, os.WNOHANG)  # its own rusage, when it ends
            if pid:
                break
            m = rss_mb(p.pid)
            now = time.monotonic() - t0
            if m is not None:
                samples.append((now, m))
                if now >= next_say:
                    print(f"  {now:7.0f} s  RSS {m:7.0f} MB", flush=True)
                    next_say += max(duration / 10, 10.0)
            time.sleep(1.0)
        reader.join(timeout=5)
    wall = time.monotonic() - t0
    code = os.waitstatus_to_exitcode(status)
    peak = usage.ru_maxrss / 1024
    end = marks.get("recorded", wall)
    view = marks.get("view", end)

    def top(lo: float, hi: float) -> str:
        got = [m for t, m in samples if lo < t <= hi]
        return f"{max(got):.0f} MB" if got else "-"

    size = args.out.stat().st_size / 1e6 if args.out.exists() else float("nan")
    print(f"exit {code}; wall {wall:.0f} s: recorded by {end:.0f} s" + (
        f", the view's copy made by {view:.0f} s" if "view" in marks else
        " (no view's copy after it: written as it ran)"))
    print(f"log {args.out}: {size:.0f} MB")
    print(f"RSS peaks (sampled each second): recording {top(-1, end)}, the view's copy "
          f"{top(end, view)}, the analysis and its figure {top(view, wall)}")
    print(f"peak RSS of the command: {peak:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
