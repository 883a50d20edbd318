"""Benchmark: the realtime rig's CPU and loop timing against the transport's own floor.

Each run measures, one after the other on this machine:

- the floor (``bench/floor.py``): the rig's message pattern exchanged by bare Zenoh
  processes at the same rate, the bare two-process state/command loop, a Zenoh ping-pong;
- the rig: ``forcerig run`` of the demo scenario's base case in realtime, with the CPU of
  every process read from /proc over a steady-state window, and the loop delay of every
  command the plant applied, from the log.

It prints, per run and as medians over the runs: cores per process and in all, us of CPU
per step (per process, and of its Python threads and Zenoh's threads apart), the ratio
to the floor; the share of commands applied one sample after their
state (and the floor loop's share), p99 and max loop delay, overruns, the loop round trip
against the ping-pong. ``--load`` keeps one core busy with ``stress-ng --cpu 1`` (installed
with apt-get if missing and we are root) for the whole run; ``--dt 0.0005`` is the 2 kHz
stretch; ``--lockstep`` measures steps per second of a lockstep run beside the lockstep
floor instead. Everything it starts is its own child and is stopped by PID.

    .venv/bin/python bench/realtime.py [--runs 3] [--seconds 60] [--load] [--dt 0.001]
    .venv/bin/python bench/realtime.py --lockstep [--runs 3] [--steps 10000]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import floor

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "scenarios" / "demo.toml"
TICK = os.sysconf("SC_CLK_TCK")
NODES = ("plant", "sensor", "controller", "bus", "recorder")


def _children(root: int) -> list[int]:
    kids: dict[int, list[int]] = {}
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
        except OSError:
            continue
        kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += kids.get(p, [])
    return out


def _role(cmd: str, orchestrator: str = "recorder") -> str:
    """A rig process's role from its command line; the orchestrator's is ``orchestrator``
    (by default "recorder": its CPU is mostly the recorder's)."""
    for name in ("plant", "sensor", "controller"):
        if f"node {name}" in cmd:
            return name
    return "bus" if "forcerig.bus.busproc" in cmd else orchestrator


def _cpu(root: int) -> dict[str, float]:
    """CPU seconds so far of every process of the tree under ``root``, by role; and by
    role and kind of thread (``ROLE/python``, ``ROLE/zenoh``), from /proc/PID/task.

    A thread keeps its process's name (``python...``) unless it named itself: Python's
    threads (the loop, the recorder, the hub's relay) do not; Zenoh's (``rx-0``,
    ``tx-0``, ``net-0``, ``acc-0``, ``app-0``...) do.
    """
    out: dict[str, float] = {}
    for p in _children(root):
        try:
            cmd = open(f"/proc/{p}/cmdline").read().replace("\0", " ")
            proc = open(f"/proc/{p}/comm").read().strip()
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        role = _role(cmd)
        for t in tasks:
            try:
                stat = open(f"/proc/{p}/task/{t}/stat").read()
            except OSError:
                continue
            comm = stat[stat.index("(") + 1:stat.rindex(")")]
            f = stat.rsplit(")", 1)[1].split()
            sec = (int(f[11]) + int(f[12])) / TICK
            kind = "python" if comm == proc else "zenoh"
            out[role] = out.get(role, 0.0) + sec
            out[f"{role}/{kind}"] = out.get(f"{role}/{kind}", 0.0) + sec
    return out


def base_scenario(tmp: Path) -> Path:
    """The demo scenario without its variants (one run, its base case)."""
    keep, skip = [], False
    for line in DEMO.read_text().splitlines():
        if line.startswith("["):
            skip = line.startswith("[variants")
        if not skip:
            keep.append(line)
    path = tmp / "demo-base.toml"
    path.write_text("\n".join(keep) + "\n")
    return path


def as_plain_user() -> None:
    """In a child before it runs the rig (``preexec_fn``): exactly a plain user's scheduling
    privileges. CAP_SYS_NICE leaves the bounding set (root's children then lack it too:
    their capabilities after exec are bounded by it) and RLIMIT_RTPRIO goes to 0, so that
    SCHED_FIFO is refused as it is to a user who was granted no realtime priority, and
    the rig takes what it takes then (a custom slice, nice for what is off the loop)."""
    import ctypes
    import resource

    if os.geteuid() == 0:
        ctypes.CDLL(None, use_errno=True).prctl(24, 23, 0, 0, 0)  # PR_CAPBSET_DROP SYS_NICE
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))


def rig_run(scen: Path, seconds: float, warmup: float, dt: float, rt_priority: int,
            out: Path, extra: tuple[str, ...] = (), plain_user: bool = False) -> dict[str, Any]:
    """One realtime run of the rig: CPU per process over the window, loop figures.
    ``extra``: more ``forcerig run`` arguments (bench/foxglove.py); ``plain_user``: with a
    plain user's privileges (:func:`as_plain_user`)."""
    from forcerig.rig.metrics.analysis import latency, loop_delays, read_log

    cmd = [sys.executable, "-m", "forcerig.rig.cli", "run", str(scen), "--clock", "realtime",
           "--set", f"run.duration={warmup + seconds + 1.0}", "--set", f"run.dt={dt}",
           "--set", f"sensor.rate_hz={round(1 / dt)}",  # a sample per step, as at 1 kHz
           "--set", f"run.rt_priority={rt_priority}", "--out", str(out), "--no-progress",
           *extra]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         cwd=ROOT, preexec_fn=as_plain_user if plain_user else None)
    assert p.stdout is not None
    said = []
    try:
        for line in p.stdout:
            said.append(line)
            if "all nodes ready" in line:
                break
        else:
            raise RuntimeError("the rig did not start:\n" + "".join(said[-8:]))
        time.sleep(warmup)
        c0, t0 = _cpu(p.pid), time.monotonic()
        time.sleep(seconds)
        c1, t1 = _cpu(p.pid), time.monotonic()
        gone = [k for k in ("plant", "sensor", "controller") if k not in c1]
        said += p.stdout.readlines()
        p.wait()
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            p.wait(30)
    window = t1 - t0
    steps = window / dt
    per = {k: (c1.get(k, 0.0) - c0.get(k, 0.0)) / window for k in NODES}
    threads = {f"{k}/{kind}": (c1.get(f"{k}/{kind}", 0.0) - c0.get(f"{k}/{kind}", 0.0)) / window
               for k in NODES for kind in ("python", "zenoh")}
    log = read_log(out)
    d = loop_delays(log)[1]
    stats = log.stats().get("plant")
    plant = dict(stats.counters) if stats is not None else {}
    e2e = latency(log).get("end to end (state sent -> its command at the plant)")
    rtt = e2e.p50_us if e2e is not None and e2e.p50_us is not None else float("nan")
    return {
        "cores_total": sum(per.values()), "per_process": per,
        "us_per_step": {k: v * dt * 1e6 for k, v in per.items()},
        "us_per_step_threads": {k: v * dt * 1e6 for k, v in threads.items()},
        "us_per_step_total": sum(per.values()) * dt * 1e6, "window_s": window,
        "steps": len(log.get("plant/state")), "window_steps": steps,
        "overruns": plant.get("overruns", 0), "watchdog_trips": plant.get("watchdog_trips", 0),
        "at_one": float(np.mean(d == 1)) if d.size else 0.0,
        "p99": float(np.percentile(d, 99)) if d.size else float("nan"),
        "max": int(d.max()) if d.size else -1,
        "hist": {int(k): int(v) for k, v in zip(*np.unique(d, return_counts=True),
                                                 strict=True)},
        "rtt_p50_us": rtt, "exit": p.returncode,
        # a node that was gone when the window closed: the run ended early (e.g. a limit
        # stop), its CPU figures cover less than the window and are not comparable
        "ended_early": gone,
        "stops": [ln.strip() for ln in said if "limit_stop" in ln or "error" in ln][:3],
        "tail": [ln.rstrip() for ln in said[-6:]],  # what the run said last (an early end)
    }


@contextlib.contextmanager
def busy_core(on: bool) -> Iterator[None]:
    """``stress-ng --cpu 1`` for the duration (installed with apt-get if missing)."""
    if not on:
        yield
        return
    if shutil.which("stress-ng") is None:
        if os.geteuid() != 0:
            raise SystemExit("--load needs stress-ng (apt-get install stress-ng, as root)")
        print("installing stress-ng (apt-get)", flush=True)
        subprocess.run(["apt-get", "install", "-y", "-qq", "stress-ng"], check=True,
                       env=dict(os.environ, DEBIAN_FRONTEND="noninteractive"))
    s = subprocess.Popen(["stress-ng", "--cpu", "1", "--quiet"], start_new_session=True)
    try:
        time.sleep(1.0)
        yield
    finally:
        os.killpg(s.pid, signal.SIGTERM)
        try:
            s.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(s.pid, signal.SIGKILL)
            s.wait()


def realtime(args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    prio = 0 if args.no_fifo else 50
    with tempfile.TemporaryDirectory() as tmp, busy_core(args.load):
        scen = base_scenario(Path(tmp))
        for i in range(args.runs):
            fl = floor.realtime_floor(args.seconds, args.dt, "peer", prio, args.warmup,
                                      work=not args.bare_floor)
            lp = floor.two_process_loop(args.seconds, args.dt, "peer", prio, args.warmup)
            pp = floor.ping_pong(1000, "peer")
            # --no-fifo: the rig asks as always, with a plain user's privileges
            rg = rig_run(scen, args.seconds, args.warmup, args.dt, 50, Path(tmp) / f"{i}.mcap",
                         plain_user=args.no_fifo)
            row = {"floor": fl, "loop_floor": lp, "ping_pong": {k: v for k, v in pp.items()
                                                               if k != "rtt_us"}, "rig": rg}
            rows.append(row)
            print(f"run {i}: " + line(row), flush=True)
    return rows


def line(r: dict[str, Any]) -> str:
    rg, fl, lp, pp = r["rig"], r["floor"], r["loop_floor"], r["ping_pong"]
    per = ", ".join(f"{k} {v:.2f}" for k, v in rg["per_process"].items())
    ratio = rg["cores_total"] / fl["cores_total"]
    early = (f"  ** THE RIG'S RUN ENDED BEFORE THE WINDOW CLOSED ({', '.join(rg['ended_early'])}"
             f" gone): {'; '.join(rg['stops']) or 'see its log'} -- figures not comparable **\n"
             if rg.get("ended_early") else "")
    return early + (f"rig {rg['cores_total']:.2f} cores ({per}) = "
            f"{rg['us_per_step_total']:.0f} us CPU "
            f"per step; floor {fl['cores_total']:.2f} -> {ratio:.2f}x;"
            f" at 1 sample {100 * rg['at_one']:.1f}% (bare loop {100 * lp['at_one']:.1f}%), p99 "
            f"{rg['p99']:.0f}, max {rg['max']}, overruns {rg['overruns']}/{rg['steps']}, "
            f"loop RTT p50 {rg['rtt_p50_us']:.0f} us = "
            f"{rg['rtt_p50_us'] / pp['p50_us']:.2f}x ping-pong ({pp['p50_us']:.0f} us)")


def summary(rows: list[dict[str, Any]], args: argparse.Namespace) -> None:
    def med(fn: Any) -> float:
        return statistics.median(fn(r) for r in rows)

    early = sum(bool(r["rig"].get("ended_early")) for r in rows)
    if early:
        print(f"\n** {early} of {len(rows)} rig run(s) ended before the window closed: the "
              "medians below mix in figures that are not comparable **")
    print(f"\nmedian of {len(rows)} run(s), {args.seconds:g} s windows at "
          f"{1 / args.dt:g} Hz{', one core busy (stress-ng)' if args.load else ''}"
          f"{', no SCHED_FIFO' if args.no_fifo else ''}:")
    print(f"  {'process':12s} {'rig cores':>10s} {'us/step':>8s} {'of Python':>10s} "
          f"{'of Zenoh':>9s} {'floor cores':>12s}")
    froles = {"plant": "plant", "sensor": "sensor", "controller": "controller", "bus": "router",
              "recorder": "recorder"}
    for k in NODES:
        print(f"  {k:12s} {med(lambda r, k=k: r['rig']['per_process'][k]):10.3f} "
              f"{med(lambda r, k=k: r['rig']['us_per_step'][k]):8.0f} "
              f"{med(lambda r, k=k: r['rig']['us_per_step_threads'][f'{k}/python']):10.0f} "
              f"{med(lambda r, k=k: r['rig']['us_per_step_threads'][f'{k}/zenoh']):9.0f} "
              f"{med(lambda r, k=k: r['floor']['per_process'].get(froles[k], 0.0)):12.3f}")
    print("  (us of CPU per plant step: all the process's threads, its Python threads -- the "
          "loop, the recorder, the CAN hub's relay --, and Zenoh's own threads)")
    rig, fl = med(lambda r: r["rig"]["cores_total"]), med(lambda r: r["floor"]["cores_total"])
    ratio = med(lambda r: r["rig"]["cores_total"] / r["floor"]["cores_total"])
    print(f"  {'all':12s} {rig:10.3f} {med(lambda r: r['rig']['us_per_step_total']):8.0f} "
          f"{'':21s}{fl:12.3f}   -> rig / floor {ratio:.2f}x (target <= "
          f"{'1.3x, the bare floor' if args.bare_floor else '1.25x, the --work floor'})")
    print(f"  commands at 1 sample: rig {100 * med(lambda r: r['rig']['at_one']):.1f}%, bare "
          f"loop {100 * med(lambda r: r['loop_floor']['at_one']):.1f}%, floor pattern "
          f"{100 * med(lambda r: r['floor']['at_one']):.1f}%; rig p99 "
          f"{med(lambda r: r['rig']['p99']):.0f}, max {med(lambda r: r['rig']['max']):.0f}; "
          f"overruns {med(lambda r: r['rig']['overruns']):.0f}")
    print(f"  loop round trip p50 {med(lambda r: r['rig']['rtt_p50_us']):.0f} us = "
          f"{med(lambda r: r['rig']['rtt_p50_us'] / r['ping_pong']['p50_us']):.2f}x the "
          f"ping-pong ({med(lambda r: r['ping_pong']['p50_us']):.0f} us)")


def lockstep(args: argparse.Namespace) -> list[dict[str, Any]]:
    from forcerig.rig.metrics.analysis import read_log

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scen = base_scenario(Path(tmp))
        for i in range(args.runs):
            fl = floor.lockstep_floor(args.steps, "peer")
            out = Path(tmp) / f"ls{i}.mcap"
            subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", str(scen), "--clock",
                            "lockstep", "--set", f"run.duration={args.steps * args.dt}",
                            "--out", str(out), "--no-progress"], cwd=ROOT, check=False,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            ns = np.asarray([m["send_ns"] for m in read_log(out).get("plant/state")])
            rate = (ns.size - 1) / ((ns[-1] - ns[0]) / 1e9)
            rows.append({"floor_steps_per_s": fl["steps_per_s"], "rig_steps_per_s": rate})
            print(f"run {i}: rig {rate:.0f} steps/s, floor {fl['steps_per_s']:.0f} steps/s -> "
                  f"{rate / fl['steps_per_s']:.2f}x (target >= 0.7x)", flush=True)
    r = statistics.median(x["rig_steps_per_s"] / x["floor_steps_per_s"] for x in rows)
    print(f"median of {len(rows)}: rig / floor {r:.2f}x")
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=3, help="runs (default 3); medians are printed")
    p.add_argument("--seconds", type=float, default=60.0, help="steady-state window, s")
    p.add_argument("--warmup", type=float, default=2.0, help="s before the window opens")
    p.add_argument("--dt", type=float, default=0.001, help="plant period, s (0.0005: 2 kHz)")
    p.add_argument("--load", action="store_true", help="keep one core busy (stress-ng)")
    p.add_argument("--no-fifo", action="store_true",
                   help="a plain user's privileges: no SCHED_FIFO for the floor, and the rig "
                   "run without CAP_SYS_NICE and with RLIMIT_RTPRIO 0 (it falls back as a "
                   "plain user's does)")
    p.add_argument("--bare-floor", action="store_true",
                   help="hold the rig against the bare floor (the transport alone) instead "
                   "of bench/floor.py --work (the transport and the rig's irreducible work)")
    p.add_argument("--lockstep", action="store_true", help="lockstep steps/s vs its floor")
    p.add_argument("--steps", type=int, default=10000, help="--lockstep: steps per run")
    p.add_argument("--json", help="write every figure to this JSON file")
    args = p.parse_args()
    rows = lockstep(args) if args.lockstep else realtime(args)
    if not args.lockstep:
        summary(rows, args)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
        print(f"figures: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
