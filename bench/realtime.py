"""Benchmark: does a realtime run hold 1 kHz on this machine, and how late are commands?

Runs a Section III scenario on the wall clock N times and prints, per run and as
medians: the plant's achieved step rate, its overruns (wake-ups more than one period
late), the loop delay histogram, the late-command fraction and per-hop latency. As a
baseline measured in the same session, a bare Zenoh ping-pong between two processes
through the same kind of router gives the transport's floor.

    .venv/bin/python bench/realtime.py [--runs 3] [--scenario III-1] [--duration 5]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from rig import scenario
from rig.analysis import analyse, read_log
from rig.orchestrator import Orchestrator

PONG = """
import sys, time, zenoh
from bus.session import open_session
s = open_session(sys.argv[1])
pub = s.declare_publisher("bench/pong", express=True)
s.declare_subscriber("bench/ping", lambda m: pub.put(m.payload.to_bytes()))
print("ready", flush=True)
sys.stdin.read()
s.close()
"""


def ping_pong(n: int = 2000) -> dict[str, Any]:
    """Round trip of a 64-byte message through a router, two processes, us."""
    import threading

    from bus.session import open_session, start_router

    router, ep = start_router()
    pong = subprocess.Popen([sys.executable, "-c", PONG, ep], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert pong.stdout is not None
    pong.stdout.readline()
    s = open_session(ep)
    got = threading.Event()
    s.declare_subscriber("bench/pong", lambda m: got.set())
    pub = s.declare_publisher("bench/ping", express=True)
    rtt = []
    payload = b"x" * 64
    time.sleep(0.2)
    for _ in range(n):
        got.clear()
        t0 = time.perf_counter_ns()
        pub.put(payload)
        if got.wait(1.0):
            rtt.append((time.perf_counter_ns() - t0) / 1e3)
        time.sleep(0.0005)
    s.close()
    pong.communicate("")
    router.close()
    rtt.sort()
    return {"p50_us": rtt[len(rtt) // 2], "p99_us": rtt[int(len(rtt) * 0.99)],
            "max_us": rtt[-1], "rtt_us": rtt}


def plot(base: dict[str, Any], log_path: Path, out: Path) -> None:
    """Every hop of one realtime run against the ping-pong floor, one histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from rig.analysis import latency_samples

    hops = latency_samples(read_log(log_path))
    fig, ax = plt.subplots(figsize=(9, 5))
    bins = np.geomspace(50, 2e4, 70)
    pp = np.asarray(base["rtt_us"])
    ax.hist(pp, bins=bins, histtype="stepfilled", color="0.85", edgecolor="0.5",
            label=f"bare Zenoh ping-pong round trip (floor): p50 {np.median(pp):.0f} us")
    for i, (name, v) in enumerate(hops.items()):
        if v:
            us = np.asarray(v) / 1e3
            ax.hist(us, bins=bins, histtype="step", lw=1.4, color=f"C{i}",
                    label=f"{name}: p50 {np.median(us):.0f}, p99 {np.percentile(us, 99):.0f} us")
    ax.set_xscale("log")
    ax.set_xlabel("latency (us, log scale)")
    ax.set_ylabel("messages")
    ax.set_title("forcerig in realtime on this machine: latency per hop vs the transport's floor"
                 " (same session)", fontsize=10)
    ax.legend(fontsize=7.5)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"plot: {out}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--scenario", default="III-1")
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--plot", help="write a latency histogram PNG of the last run here")
    args = p.parse_args()
    base = ping_pong()
    print(f"baseline: zenoh ping-pong through a router, 64 B: round trip p50 "
          f"{base['p50_us']:.0f} us, p99 {base['p99_us']:.0f} us, max {base['max_us']:.0f} us")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            s = scenario.load(args.scenario, {"run.clock": "realtime",
                                              "run.duration": args.duration})
            out = Path(tmp) / f"rt{i}.mcap"
            res = Orchestrator(s, out, progress=False, log=open("/dev/null", "w")).run()
            if not res.ok:
                print(f"run {i}: FAILED {res.failure}")
                return 1
            a = analyse(out)
            states = read_log(out).get("plant/state")
            span = (states[-1]["send_ns"] - states[0]["send_ns"]) / 1e9
            rate = (len(states) - 1) / span
            plant = a["stats"]["plant"]["counters"]
            e2e = a["latency"]["end to end (state sent -> its command at the plant)"]
            row = {"rate_hz": rate, "overruns": plant.get("overruns", 0),
                   "late": a["loop_delay"]["late_fraction"],
                   "rtt_p50": e2e["p50_us"], "rtt_p99": e2e["p99_us"],
                   "hops": {k: (v["p50_us"], v["p99_us"]) for k, v in a["latency"].items()}}
            rows.append(row)
            print(f"run {i}: plant {rate:.1f} Hz, overruns {row['overruns']}/{len(states) - 1}, "
                  f"late commands {100 * row['late']:.1f}%, loop delay "
                  f"{a['loop_delay']['histogram']}, loop round trip p50 {row['rtt_p50']:.0f} us "
                  f"p99 {row['rtt_p99']:.0f} us")
        med = {k: statistics.median(r[k] for r in rows)
               for k in ("rate_hz", "overruns", "late", "rtt_p50", "rtt_p99")}
        print(f"median of {args.runs}: plant {med['rate_hz']:.1f} Hz, overruns "
              f"{med['overruns']:.0f}, late commands {100 * med['late']:.1f}%, loop round trip "
              f"p50 {med['rtt_p50']:.0f} us ({med['rtt_p50'] / base['p50_us']:.1f}x the "
              f"ping-pong floor), p99 {med['rtt_p99']:.0f} us")
        print("per hop, median over runs of (p50, p99) us:")
        for hop in rows[0]["hops"]:
            p50 = statistics.median(r["hops"][hop][0] for r in rows)
            p99 = statistics.median(r["hops"][hop][1] for r in rows)
            print(f"  {hop:55s} {p50:7.0f} {p99:7.0f}")
        if args.plot:
            plot(base, out, Path(args.plot))
    return 0


if __name__ == "__main__":
    sys.exit(main())
