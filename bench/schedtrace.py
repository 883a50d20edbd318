"""Where the plant's loop waited for a CPU: the kernel's scheduler trace of one realtime run.

An overrun is the plant waking, or being let run again, more than a period late. Which
process had the CPUs meanwhile is something no log of the rig can say; the kernel's
scheduler events can. This records ``sched_switch`` and ``sched_waking`` (tracefs, with
each task's process) over one ``forcerig`` command that it runs as its own child, then,
for every time the plant's loop thread waited at least ``--min-wait-us`` between being
made runnable (woken, or preempted while running) and running, says who ran on every CPU
meanwhile, by process role (plant, sensor, controller, bus, orchestrator and recorder)
and thread name (Zenoh's are ``rx-0``, ``tx-0``, ``net-0``, ...). ``swapper`` is a CPU
left idle. It found how a plain user's demos lost their timing (docs/realtime.md).

    sudo .venv/bin/python bench/schedtrace.py [--plain] [--min-wait-us 700] [--top 10]
        [--json] [-- demo --set run.duration=2]

After ``--`` comes the forcerig command (default: ``demo --no-progress``); ``--out DIR`` is
added for it. ``--plain`` runs it with a plain user's scheduling privileges
(``realtime.as_plain_user``). Needs root: it mounts tracefs at ``/sys/kernel/tracing``
where it is not mounted (and unmounts it after), and says why and exits 2 where it cannot.
Tracing is off again and tracefs as it was when it ends, however it ends; the child is
stopped by PID.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realtime import ROOT, _role, as_plain_user

from forcerig.rig.launch.pool import stop_all

TRACEFS = (Path("/sys/kernel/tracing"), Path("/sys/kernel/debug/tracing"))
EVENTS = ("sched/sched_switch", "sched/sched_waking")
BUFFER_KB = 98304  # per CPU: a 16 s demo writes ~13 MB a CPU
_LINE = re.compile(r"^\s*(?P<comm>.+?)-(?P<tid>\d+)\s+\(\s*(?P<tgid>\d+|-+)\)\s+\[(?P<cpu>\d+)\]"
                   r"\s+\S+\s+(?P<t>[\d.]+): (?P<ev>sched_switch|sched_waking): (?P<rest>.*)$")
_SWITCH = re.compile(r"prev_comm=(?P<pc>.*?) prev_pid=(?P<pp>\d+) .*?prev_state=(?P<ps>\S+)"
                     r" ==> next_comm=(?P<nc>.*?) next_pid=(?P<np>\d+)")
_WAKING = re.compile(r"comm=(?P<c>.*?) pid=(?P<p>\d+) ")


def tracefs() -> Path | None:
    """The tracefs directory where this process may write, or None."""
    for d in TRACEFS:
        if (d / "tracing_on").exists() and os.access(d / "tracing_on", os.W_OK):
            return d
    return None


@contextlib.contextmanager
def mounted() -> Iterator[tuple[Path | None, str]]:
    """(tracefs, "") where it is mounted; else, as root, it mounted at /sys/kernel/tracing
    for the block and unmounted after; else (None, why not)."""
    d = tracefs()
    if d is not None:
        yield d, ""
        return
    if os.geteuid() != 0:
        yield None, "needs root (tracefs is root's)"
        return
    p = subprocess.run(["mount", "-t", "tracefs", "nodev", str(TRACEFS[0])],
                       capture_output=True, text=True)
    if p.returncode != 0:
        yield None, f"no tracefs here (mount -t tracefs: {p.stderr.strip() or p.returncode})"
        return
    try:
        yield tracefs(), ""
    finally:
        subprocess.run(["umount", str(TRACEFS[0])], capture_output=True)


@contextlib.contextmanager
def tracing(d: Path) -> Iterator[None]:
    """The scheduler events on, with tgids and a monotonic clock; tracefs as it was after."""
    files = ["tracing_on", "buffer_size_kb", "trace_clock", "options/record-tgid",
             *(f"events/{e}/enable" for e in EVENTS)]
    before = {}
    for f in files:
        text = (d / f).read_text().strip()
        m = re.search(r"\[(\w+)\]", text)  # trace_clock lists them all, the one in use in []
        before[f] = m[1] if m else text.split()[0]
    try:
        (d / "tracing_on").write_text("0")
        (d / "trace").write_text("")
        (d / "buffer_size_kb").write_text(str(BUFFER_KB))
        (d / "trace_clock").write_text("mono")
        (d / "options/record-tgid").write_text("1")
        for e in EVENTS:
            (d / f"events/{e}/enable").write_text("1")
        (d / "tracing_on").write_text("1")
        yield
    finally:
        (d / "tracing_on").write_text("0")
        for f in reversed(files):
            with contextlib.suppress(OSError):
                (d / f).write_text(before[f])


@dataclass
class Trace:
    """The events of a trace, per CPU the tasks that ran, and who each task is."""

    switches: list[tuple[float, int, int, str, int]] = field(default_factory=list)
    wakings: list[tuple[float, int]] = field(default_factory=list)  # (t, tid woken)
    tgid: dict[int, int] = field(default_factory=dict)
    comm: dict[int, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, lines: Iterator[str]) -> Trace:
        tr = cls()
        for line in lines:
            m = _LINE.match(line)
            if m is None:
                continue
            tid, t = int(m["tid"]), float(m["t"])
            if m["tgid"].isdigit():
                tr.tgid[tid] = int(m["tgid"])
            tr.comm.setdefault(tid, m["comm"])
            if m["ev"] == "sched_switch":
                s = _SWITCH.match(m["rest"])
                if s:
                    nxt = int(s["np"])
                    tr.comm[nxt] = s["nc"]
                    tr.switches.append((t, int(m["cpu"]), int(s["pp"]), s["ps"], nxt))
            else:
                w = _WAKING.match(m["rest"])
                if w:
                    tr.wakings.append((t, int(w["p"])))
        return tr

    def spans(self) -> list[tuple[float, float, int]]:
        """(start, end, tid) of every stretch a task ran on a CPU, by start."""
        out, cur = [], {}
        for t, cpu, _prev, _state, nxt in self.switches:
            if cpu in cur:
                out.append((cur[cpu][1], t, cur[cpu][0]))
            cur[cpu] = (nxt, t)
        return sorted(out)

    def waits(self, tid: int) -> list[tuple[float, float, str]]:
        """(made runnable, ran, why) of each wait of thread ``tid`` for a CPU."""
        events = [(t, 0, p) for t, p in self.wakings if p == tid]
        events += [(t, 1, (prev, state, nxt)) for t, _c, prev, state, nxt in self.switches
                   if tid in (prev, nxt)]
        events.sort(key=lambda e: (e[0], e[1]))
        out, since = [], None
        for t, kind, what in events:
            if kind == 0:
                if since is None:
                    since = (t, "woken")
                continue
            prev, state, nxt = what  # type: ignore[misc]
            if prev == tid and state.startswith("R"):
                since = (t, "preempted")
            if nxt == tid and since is not None:
                out.append((since[0], t, since[1]))
                since = None
        return out


def roles_of(pids: dict[int, str], tr: Trace) -> dict[int, str]:
    """Every traced thread of the run's processes, named ``role:thread``."""
    role = {pid: _role(cmd, "orchestrator") for pid, cmd in pids.items()}
    return {tid: f"{role[g]}:{tr.comm.get(tid, '?')}" for tid, g in tr.tgid.items()
            if g in role}


def loop_threads(pids: dict[int, str], tr: Trace, role: str) -> list[int]:
    """Each process of ``role``'s loop thread: its busiest thread named like Python's."""
    busy: Counter[int] = Counter(nxt for _t, _c, _p, _s, nxt in tr.switches)
    out = []
    for pid, cmd in pids.items():
        if _role(cmd) != role:
            continue
        mine = [t for t, g in tr.tgid.items() if g == pid and tr.comm.get(t) == "python"]
        if mine:
            out.append(max(mine, key=lambda t: busy[t]))
    return out


def loop_start(tr: Trace, tid: int, steady: int = 20) -> float:
    """When the paced loop began: the first of ``steady`` sleeps in a row each under 4 ms
    after the one before (what comes before it is the process starting up, not the run)."""
    sleeps = [t for t, _c, prev, state, _n in tr.switches if prev == tid and state == "S"]
    for i in range(len(sleeps) - steady):
        if all(sleeps[j + 1] - sleeps[j] < 0.004 for j in range(i, i + steady)):
            return sleeps[i]
    return float("inf")


def report(tr: Trace, pids: dict[int, str], min_wait_us: float, top: int) -> dict:
    """The plant's waits, and who ran meanwhile in the longest."""
    names = roles_of(pids, tr)
    spans = tr.spans()
    starts = [s[0] for s in spans]
    longest = max((e - s for s, e, _ in spans), default=0.0)
    runs = []
    for tid in loop_threads(pids, tr, "plant"):
        begun = loop_start(tr, tid)
        waits = [w for w in tr.waits(tid) if w[0] >= begun]
        us = sorted((b - a) * 1e6 for a, b, _ in waits)
        long_ = sorted((w for w in waits if (w[1] - w[0]) * 1e6 >= min_wait_us),
                       key=lambda w: w[0] - w[1])[:top]
        shown = []
        for a, b, why in long_:
            occ: defaultdict[str, float] = defaultdict(float)
            i = bisect.bisect_left(starts, a - longest)
            for s, e, who in spans[i:]:
                if s > b:
                    break
                if e > a and who != tid:
                    occ[names.get(who, tr.comm.get(who, "?")) + f"-{who}"] += min(e, b) - max(s, a)
            shown.append({"at": a, "waited_us": round((b - a) * 1e6), "after": why,
                          "ran": {k: round(v * 1e6) for k, v in
                                  sorted(occ.items(), key=lambda kv: -kv[1])[:8]}})
        runs.append({"plant_loop_thread": tid, "loop_start": begun, "waits": len(us),
                     "p50_us": round(us[len(us) // 2]) if us else 0,
                     "p99_us": round(us[int(len(us) * 0.99)]) if us else 0,
                     "max_us": round(us[-1]) if us else 0,
                     "at_least_min": sum(1 for u in us if u >= min_wait_us),
                     "longest": shown})
    return {"min_wait_us": min_wait_us, "runs": runs}


def run_traced(d: Path, cmd: list[str], plain: bool) -> tuple[int, dict[int, str], Path]:
    """Run ``cmd`` traced; (its exit code, the rig's processes, the trace file)."""
    pids: dict[int, str] = {}
    out = Path(tempfile.mkdtemp(prefix="schedtrace-")) / "trace.txt"
    with tracing(d):
        # its output to our stderr: our stdout is the report's (--json)
        child = subprocess.Popen(cmd, cwd=ROOT, stdout=sys.stderr, text=True,
                                 start_new_session=True,
                                 preexec_fn=as_plain_user if plain else None)
        try:
            pids[child.pid] = "orchestrator"
            while child.poll() is None:  # its children: the nodes and the bus process
                with contextlib.suppress(OSError):
                    kids = Path(f"/proc/{child.pid}/task/{child.pid}/children").read_text()
                    for p in kids.split():
                        if int(p) not in pids:
                            with contextlib.suppress(OSError):
                                pids[int(p)] = Path(f"/proc/{p}/cmdline").read_bytes() \
                                    .replace(b"\0", b" ").decode()
                time.sleep(0.5)
        finally:
            stop_all({"run": child})  # ours, by PID (its group: it stops its own children)
        (d / "tracing_on").write_text("0")
        with out.open("w") as f, (d / "trace").open() as src:
            for line in src:
                f.write(line)
    return child.returncode, pids, out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--plain", action="store_true",
                   help="run with a plain user's scheduling privileges (no CAP_SYS_NICE, "
                   "RLIMIT_RTPRIO 0)")
    p.add_argument("--min-wait-us", type=float, default=700.0,
                   help="the waits worth showing, us (default 700)")
    p.add_argument("--top", type=int, default=10, help="longest waits shown per run")
    p.add_argument("--out", default=None, help="the command's --out (default: a temp dir)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("command", nargs="*", help="after --: the forcerig command "
                   "(default: demo --no-progress)")
    a = p.parse_args(argv)
    out = a.out or tempfile.mkdtemp(prefix="schedtrace-run-")
    cmd = [sys.executable, "-m", "forcerig.rig.cli",
           *(a.command or ["demo", "--no-progress"]), "--out", out]
    with mounted() as (d, why):
        if d is None:
            print(f"bench/schedtrace.py: cannot trace here: {why}", file=sys.stderr)
            return 2
        code, pids, path = run_traced(d, cmd, a.plain)
    with path.open() as f:
        tr = Trace.parse(f)
    rep = report(tr, pids, a.min_wait_us, a.top)
    rep.update(command=cmd[2:], exit_code=code, trace=str(path))
    if a.json:
        print(json.dumps(rep))  # one line
        return 0
    print(f"\n{' '.join(cmd[3:])}: exit {code}; trace {path}")
    for r in rep["runs"]:
        print(f"plant loop thread {r['plant_loop_thread']}: {r['waits']} waits for a CPU, "
              f"p50 {r['p50_us']} us, p99 {r['p99_us']}, max {r['max_us']}; "
              f"{r['at_least_min']} of at least {a.min_wait_us:g} us")
        for w in r["longest"]:
            ran = ", ".join(f"{k} {v}" for k, v in w["ran"].items())
            print(f"  {w['waited_us']:6d} us after {w['after']:9s} ran meanwhile (us): {ran}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
