"""What this machine and this user give a realtime run, and why a run missed its timing.

A realtime run keeps its 1 kHz only if its loop nodes wake on time; three things measured
here explain most runs that did not (``docs/realtime.md``):

- **no realtime priority**: a loop node ran without SCHED_FIFO (``bus/timing/sched.py``), so any
  other runnable task could delay its wake-up by a slice;
- **host steal**: the hypervisor ran other guests on this VM's CPUs (``/proc/stat``'s
  steal), stalls no priority inside the guest can prevent;
- **busy machine**: other processes than the rig's took CPU while it ran.

The parts, pure where they can be (each ``/proc`` reader takes the text, or the folder, so
that tests feed it fake contents):

- the host over a window: :class:`CpuTimes` (``/proc/stat``'s ``cpu`` line), two of them a
  :class:`HostWindow` (steal share, busy cores); the CPU seconds of given PIDs
  (:func:`pid_cpu_seconds`, :func:`read_pid_cpu`) give the rig's own cores, and the busy
  cores less those are the other processes'. :func:`take_sample` / :func:`measure` do
  both at once for a caller that holds the rig's PIDs;
- :class:`Cause`, :func:`causes` and :func:`format_causes`: what a run that missed its
  timing says under TIMING NOT MET, each cause with its figure and its remedy;
- :class:`Report`, :func:`doctor_report` and :func:`format_report`: ``forcerig doctor``;
- :func:`realtime_setup`: ``./dev realtime-setup USER``, which lets USER's processes take
  SCHED_FIFO (a group ``realtime`` with an rtprio limit), editing ``ROOT/etc`` itself.

This module imports only the standard library (``bus/timing/sched.py``, stdlib too, is loaded
lazily, from beside this file when the package is not installed), so that root can run
``./dev realtime-setup`` for another account with the system's python3 and no venv:
``python3 -I rig/launch/machine.py realtime-setup USER`` (:func:`main`, which also offers
``doctor`` to a user without the venv).
"""

from __future__ import annotations

import argparse
import contextlib
import grp
import importlib.util
import json
import os
import platform
import pwd
import re
import shutil
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Final

if TYPE_CHECKING:
    from forcerig.bus.timing.sched import Scheduling

PROC: Final = Path("/proc")
#: The unit of /proc/stat's and /proc/PID/stat's CPU times: USER_HZ jiffies a second.
CLK_TCK: Final = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

#: Above this share of all CPU time stolen by the hypervisor, steal alone can fail a run.
#: 1% is 10 ms a second with the vCPU not running, and a hypervisor takes a vCPU away for
#: a host slice at a time (the stalls measured here were 1.5-2.5 ms, docs/realtime.md):
#: that is several lost periods a second: late steps the theory replayed at the run's
#: timing reads, and, once they are many, a plant too far behind the wall clock to be a
#: realtime run (``rig/judging/timing.py`` MAX_LAG_SHARE, MAX_LATE_SHARE).
#: Below it the figure is the sample's grain: over 1 s on 2 cores at USER_HZ 100 one jiffy
#: is 0.5%, and this host idles at ~0.6%.
STEAL_SHARE: Final = 0.01
#: Above this share of the machine's cores used by other processes (0.3 of a core on 2),
#: the machine counts as busy. A competitor at 0.3 core is runnable ~15% of the time on
#: each of 2 cores, so a fair-class node's wake-up finds it in the way about one period in
#: seven, where a run may be late one step in a thousand; under it are a shell, an editor,
#: a desktop at rest and this module's own sampling.
OTHER_SHARE: Final = 0.15

NO_REALTIME: Final = "no realtime priority"
HOST_STEAL: Final = "host steal"
BUSY_MACHINE: Final = "busy machine"

#: The group whose members may take SCHED_FIFO, and the limit ``./dev realtime-setup``
#: gives it: 95 leaves 96-99 to the kernel's own threads (watchdogs, migration).
REALTIME_GROUP: Final = "realtime"
REALTIME_RTPRIO: Final = 95
LIMITS_FILE: Final = "etc/security/limits.d/95-forcerig-realtime.conf"
LIMITS_TEXT: Final = f"""\
# forcerig: the members of the group `{REALTIME_GROUP}` may take SCHED_FIFO up to priority
# {REALTIME_RTPRIO} (RLIMIT_RTPRIO), so that the rig's realtime nodes get it without root
# (the scenario key run.rt_priority, default 50; see forcerig's docs/realtime.md).
# Written by forcerig's `./dev realtime-setup USER` (rig/launch/machine.py); to undo it,
# remove this file and the group (groupdel {REALTIME_GROUP}).
@{REALTIME_GROUP} - rtprio {REALTIME_RTPRIO}
"""
#: A user's name as the shadow tools take it (Debian's NAME_REGEX, with capitals): no ':',
#: ',' or space that would break a line of /etc/group.
_USER_NAME: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*\$?")
#: The command ``forcerig doctor``'s remedies offer for a deterministic run with an
#: injected delay (a run's own causes name its own experiment).
LOCKSTEP_CMD: Final = "forcerig demo --clock lockstep --link command.delay=1ms"


def _sched() -> ModuleType:
    """``forcerig.bus.timing.sched``; run as a file by a python3 without the package (./dev
    realtime-setup, a user without the venv), the same file loaded from this repository."""
    try:
        from forcerig.bus.timing import sched
    except ImportError:
        name = "_forcerig_bus_sched"
        if name not in sys.modules:
            path = Path(__file__).resolve().parents[2] / "bus" / "timing" / "sched.py"
            spec = importlib.util.spec_from_file_location(name, path)
            if spec is None or spec.loader is None:
                raise
            mod = importlib.util.module_from_spec(spec)
            sys.modules[name] = mod  # its dataclass looks its module up while being made
            spec.loader.exec_module(mod)
        return sys.modules[name]
    return sched


# -- the host over a window ------------------------------------------------------------

@dataclass(frozen=True)
class CpuTimes:
    """/proc/stat's ``cpu`` line (all CPUs together), in jiffies (USER_HZ) since boot.

    ``guest`` and ``guest_nice`` are left out: the kernel counts them in ``user`` and
    ``nice`` already.
    """

    user: int
    nice: int
    system: int
    idle: int
    iowait: int
    irq: int
    softirq: int
    steal: int

    @classmethod
    def parse(cls, stat_text: str) -> CpuTimes:
        """From the text of /proc/stat (fields an old kernel lacks count 0)."""
        for line in stat_text.splitlines():
            if line.startswith("cpu "):
                nums = [int(x) for x in line.split()[1:9]]
                return cls(*(nums + [0] * (8 - len(nums))))
        raise ValueError("no 'cpu' line in this /proc/stat text")

    @property
    def total(self) -> int:
        """Every jiffy the CPUs spent, idle and stolen ones too."""
        return (self.user + self.nice + self.system + self.idle + self.iowait + self.irq
                + self.softirq + self.steal)

    @property
    def busy(self) -> int:
        """The jiffies the CPUs spent running something (user, system, interrupts)."""
        return self.user + self.nice + self.system + self.irq + self.softirq


def cores_in(stat_text: str) -> int:
    """The CPUs /proc/stat counts (its ``cpuN`` lines: the online ones)."""
    return sum(1 for line in stat_text.splitlines() if re.match(r"cpu\d+\s", line)) or 1


def read_stat(proc: Path = PROC) -> str:
    """The text of ``proc``/stat."""
    return (proc / "stat").read_text()


#: What each preemption model means for a 1 kHz loop (the kernel's own names).
PREEMPT_MEANING: Final = {
    "none": "a realtime wake-up waits for the running task to reach a scheduling point, so "
            "some steps will be late",
    "voluntary": "a realtime wake-up waits for the running task's next voluntary scheduling "
                 "point: a few steps may be late",
    "full": "a realtime wake-up preempts the running task at once, outside a few short "
            "kernel sections: what a 1 kHz loop needs",
    "lazy": "a realtime wake-up preempts the running task at once (fair tasks at the next "
            "tick): what a 1 kHz loop needs",
    "rt": "PREEMPT_RT: almost every kernel section preempts at once: the best a 1 kHz loop "
          "can have",
}


@dataclass(frozen=True)
class KernelTiming:
    """What the kernel does to a 1 kHz loop's wake-ups: its preemption model (and where
    it was read), the cpuidle driver, and the host's steal since boot."""

    preempt: str  # none | voluntary | full | lazy | rt | dynamic | "" (not known)
    preempt_from: str  # where it was read
    cpuidle: str  # the driver ("none": no cpuidle)
    halt_poll_ns: int | None  # haltpoll's guest_halt_poll_ns, where that driver is on
    steal_share: float | None  # of all CPU time since boot

    def lines(self) -> list[str]:
        """What each means, one line each."""
        p = self.preempt or "unknown"
        why = PREEMPT_MEANING.get(self.preempt, "the model in force could not be read: "
                                  "mount debugfs for /sys/kernel/debug/sched/preempt")
        out = [f"preempt={p} ({self.preempt_from}): {why}"]
        if self.cpuidle == "haltpoll":
            poll = ("halts at once" if self.halt_poll_ns == 0 else
                    f"polls {self.halt_poll_ns} ns first" if self.halt_poll_ns else "polls first")
            out.append(f"cpuidle haltpoll: an idle vCPU {poll}; waking one from a halt costs "
                       "the hypervisor's exit and entry (tens of us), on each period")
        elif self.cpuidle in ("none", ""):
            out.append("cpuidle none: an idle CPU waits in the kernel's default idle loop")
        else:
            out.append(f"cpuidle {self.cpuidle}: deep idle states add their exit latency "
                       "(up to ~100 us) to a wake-up from idle")
        if self.steal_share is not None:
            out.append(f"host steal {self.steal_share:.2%} of CPU time since boot: each slice "
                       "the hypervisor takes is a period or more this loop does not run"
                       + (" (over the 1% at which steal alone can fail a run)"
                          if self.steal_share > STEAL_SHARE else ""))
        return out


def kernel_timing(proc: Path = PROC, sys_root: Path = Path("/sys"),
                  uname_v: str | None = None) -> KernelTiming:
    """Read the preemption model (``sys/kernel/debug/sched/preempt`` where debugfs is
    mounted, else ``preempt=`` on ``proc/cmdline``, else the build, ``uname -v``), the
    cpuidle driver and the steal since boot."""
    preempt, where = "", ""
    text = _read(sys_root / "kernel/debug/sched/preempt")
    if text:  # "none voluntary (full) lazy": the one in force in parentheses
        for word in text.split():
            if word.startswith("(") and word.endswith(")"):
                preempt, where = word.strip("()"), "/sys/kernel/debug/sched/preempt"
    if not preempt:
        for word in _read(proc / "cmdline").split():
            if word.startswith("preempt="):
                preempt, where = word.split("=", 1)[1], "preempt= on /proc/cmdline"
    if not preempt:
        build = platform.version() if uname_v is None else uname_v
        where = "as built (uname -v)"
        preempt = ("rt" if "PREEMPT_RT" in build else "dynamic" if "PREEMPT_DYNAMIC" in build
                   else "full" if "PREEMPT " in f"{build} " else "voluntary")
    driver = _read(sys_root / "devices/system/cpu/cpuidle/current_driver").strip() or "none"
    poll = None
    if driver == "haltpoll":
        got = _read(sys_root / "module/haltpoll/parameters/guest_halt_poll_ns").strip()
        poll = int(got) if got.isdigit() else None
    steal = None
    stat = _read(proc / "stat")
    if stat:
        t = CpuTimes.parse(stat)
        steal = t.steal / t.total if t.total else None
    return KernelTiming(preempt, where, driver, poll, steal)


def _read(path: Path) -> str:
    """A file's text, "" where it cannot be read."""
    try:
        return path.read_text()
    except OSError:
        return ""


@dataclass(frozen=True)
class HostWindow:
    """The whole machine between two looks at /proc/stat.

    ``steal_share``: the share of all CPU time in the window the hypervisor gave to other
    guests; ``busy_cores``: the cores' worth of CPU time spent running anything (the rig's
    processes among them: :meth:`other_cores` takes them out); ``cores``: the CPUs.
    """

    wall_s: float
    steal_share: float
    busy_cores: float
    cores: int

    @classmethod
    def between(cls, before: CpuTimes, after: CpuTimes, wall_s: float, cores: int,
                hz: float = CLK_TCK) -> HostWindow:
        """The window from two :class:`CpuTimes` taken ``wall_s`` seconds apart."""
        if wall_s <= 0:
            raise ValueError(f"a window of {wall_s} s: the second sample must be later")
        total = after.total - before.total
        steal = after.steal - before.steal
        return cls(wall_s, steal / total if total > 0 else 0.0,
                   (after.busy - before.busy) / hz / wall_s, cores)

    def other_cores(self, rig_cores: float) -> float:
        """The cores other processes than the rig's used (the busy ones less the rig's)."""
        return max(self.busy_cores - rig_cores, 0.0)

    def to_dict(self) -> dict[str, float]:
        """As JSON takes it."""
        return asdict(self)


def pid_cpu_seconds(stat_text: str, hz: float = CLK_TCK) -> float:
    """A process's CPU seconds (user + system) from the text of its /proc/PID/stat.

    The process's line sums all its threads, the exited ones too, so its tasks
    (/proc/PID/task/*) need no summing. The name (field 2) may hold spaces and
    parentheses: the fields are counted after its last ')'.
    """
    rest = stat_text[stat_text.rindex(")") + 1:].split()
    # rest[0] is field 3 (state): utime and stime are fields 14 and 15
    return (int(rest[11]) + int(rest[12])) / hz


def read_pid_cpu(pids: Iterable[int], proc: Path = PROC,
                 hz: float = CLK_TCK) -> dict[int, float]:
    """The CPU seconds of each of ``pids`` still there (one gone is left out)."""
    out: dict[int, float] = {}
    for pid in pids:
        try:
            out[pid] = pid_cpu_seconds((proc / str(pid) / "stat").read_text(), hz)
        except (OSError, ValueError, IndexError):
            continue
    return out


def cores_used(before: Mapping[int, float], after: Mapping[int, float],
               wall_s: float) -> float:
    """The cores a set of processes used over ``wall_s`` from their CPU seconds at its two
    ends. A PID only in ``after`` started within the window (all its CPU counts); one only
    in ``before`` ended within it, and its last CPU is not known: sample before the rig's
    processes are reaped."""
    if wall_s <= 0:
        return 0.0
    return sum(max(t - before.get(pid, 0.0), 0.0) for pid, t in after.items()) / wall_s


@dataclass(frozen=True)
class HostSample:
    """One look at the machine: when (monotonic s), /proc/stat, the CPU of given PIDs."""

    at: float
    cpu: CpuTimes
    cores: int
    pid_cpu: Mapping[int, float] = field(default_factory=dict)


def take_sample(pids: Iterable[int] = (), proc: Path = PROC) -> HostSample:
    """Look at the machine now, with the CPU seconds of ``pids`` (the rig's processes)."""
    text = read_stat(proc)
    return HostSample(time.monotonic(), CpuTimes.parse(text), cores_in(text),
                      read_pid_cpu(pids, proc))


def measure(before: HostSample, after: HostSample,
            hz: float = CLK_TCK) -> tuple[HostWindow, float]:
    """The window between two samples and the cores the sampled PIDs used over it."""
    wall = after.at - before.at
    return (HostWindow.between(before.cpu, after.cpu, wall, after.cores, hz),
            cores_used(before.pid_cpu, after.pid_cpu, wall))


# -- who runs: the account and what it may take ----------------------------------------

@dataclass(frozen=True)
class Account:
    """The user a run's processes run as, and what the kernel lets it take.

    ``rtprio``: the soft RLIMIT_RTPRIO (the highest SCHED_FIFO priority it may take
    without CAP_SYS_NICE); ``in_group``: a member of the group ``realtime`` in the group
    database; ``session_has_group``: this login carries that group already (a user added
    to it keeps the old limit and groups until it logs in again).
    """

    name: str
    uid: int
    rtprio: int = 0
    in_group: bool = False
    session_has_group: bool = False

    @classmethod
    def current(cls) -> Account:
        """This process's user."""
        uid = os.geteuid()
        try:
            entry = pwd.getpwuid(uid)
            name, primary = entry.pw_name, entry.pw_gid
        except KeyError:  # a uid without an account (a container's)
            name, primary = str(uid), -1
        in_group = has = False
        with contextlib.suppress(KeyError):
            g = grp.getgrnam(REALTIME_GROUP)
            in_group = name in g.gr_mem or primary == g.gr_gid
            has = g.gr_gid in os.getgroups() or os.getegid() == g.gr_gid
        return cls(name, uid, _sched().rtprio_limit(), in_group, has)


def group_exists(name: str = REALTIME_GROUP) -> bool:
    """The group is known to this machine's group database."""
    try:
        grp.getgrnam(name)
    except KeyError:
        return False
    return True


def cap_sys_nice(status_text: str) -> bool:
    """CAP_SYS_NICE (bit 23) is in the effective set, from the text of /proc/PID/status."""
    m = re.search(r"^CapEff:\s*([0-9a-fA-F]+)", status_text, re.M)
    return bool(m) and bool(int(m.group(1), 16) >> 23 & 1)


def read_int(path: Path) -> int | None:
    """An integer file of /proc/sys, or None where it is not there."""
    try:
        return int(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def rt_throttle_text(runtime_us: int | None, period_us: int | None) -> str:
    """What the kernel's realtime throttling (sched_rt_runtime_us / sched_rt_period_us)
    means for the rig."""
    if runtime_us is None or period_us is None:
        return "not known (no /proc/sys/kernel/sched_rt_runtime_us)"
    if runtime_us < 0:
        return ("off (sched_rt_runtime_us -1): SCHED_FIFO tasks may take every cycle "
                "(a runaway one can stall its CPU)")
    if runtime_us == 0:
        return ("sched_rt_runtime_us 0: no SCHED_FIFO task may run here, even as root: "
                "the nodes' SCHED_FIFO is refused")
    share = runtime_us / period_us if period_us else 1.0
    if share >= 1:
        return (f"sched_rt_runtime_us {runtime_us} of {period_us}: SCHED_FIFO tasks may "
                "take every cycle (no throttling)")
    return (f"SCHED_FIFO tasks may use {share:.0%} of each {period_us / 1000:.0f} ms "
            f"(sched_rt_runtime_us {runtime_us}): the rig's nodes sleep most of each period, "
            "but when they fill a CPU the kernel stops them for the rest (a stall)")


# -- the rig's processes ----------------------------------------------------------------

@dataclass(frozen=True)
class RigProcess:
    """One process of a realtime run and what it asks for: SCHED_FIFO at the run's base
    priority less ``below``; on the loop (``loop``: refused SCHED_FIFO, a cause), and the
    custom slice if the wall clock paces it (``paced``: the plant)."""

    name: str
    below: int
    loop: bool
    paced: bool = False


#: The rig's processes as they ask (plant/node.py, sensor/node.py, controller/node.py:
#: ``loop_scheduling(scen.run, BELOW[, paced=True])``; rig/launch/orchestrator.py: the
#: bus process at base - 2 and the recorder at base - RECORDER_BELOW, no slice; without
#: SCHED_FIFO both give way: ``bus.timing.sched.give_way``).
#: tests/test_machine.py holds this table to those sources.
RIG_PROCESSES: Final = (RigProcess("plant", 0, True, True), RigProcess("sensor", 5, True),
                        RigProcess("controller", 5, True), RigProcess("bus", 2, False),
                        RigProcess("recorder", 3, False))
#: The nodes on the control loop: one of them without SCHED_FIFO is a cause.
LOOP_NODES: Final = tuple(p.name for p in RIG_PROCESSES if p.loop)
#: The node the wall clock paces: without SCHED_FIFO, the one that takes a custom slice.
PACED_NODES: Final = tuple(p.name for p in RIG_PROCESSES if p.paced)
#: run.rt_priority's and run.rt_slice_us's defaults (bus/config.py RunCfg).
DEFAULT_RT_PRIORITY: Final = 50
DEFAULT_SLICE_US: Final = 100


def rig_asks(base: int = DEFAULT_RT_PRIORITY,
             slice_us: int = DEFAULT_SLICE_US) -> dict[str, tuple[int, int]]:
    """What each process of a realtime run asks for: (SCHED_FIFO priority, slice in us),
    as ``bus.runtime.node.node_priority`` gives it (never under 1; 0 when the base is 0)."""
    return {p.name: (max(base - p.below, 1) if base > 0 else 0, slice_us if p.paced else 0)
            for p in RIG_PROCESSES}


def predict_rig(base: int = DEFAULT_RT_PRIORITY,
                slice_us: int = DEFAULT_SLICE_US) -> dict[str, Scheduling]:
    """What each process of a realtime run would get here, as this user
    (``bus.timing.sched.predict``: asked in a thread thrown away)."""
    sched = _sched()
    off_loop = {p.name for p in RIG_PROCESSES if not p.loop}  # they give way without FIFO
    return {name: sched.predict(prio, sl, sched.OFF_LOOP_NICE if name in off_loop else 0)
            for name, (prio, sl) in rig_asks(base, slice_us).items()}


# -- the causes of a missed timing -------------------------------------------------------

@dataclass(frozen=True)
class Cause:
    """One reason a realtime run missed its timing: its ``name`` (:data:`NO_REALTIME`,
    :data:`HOST_STEAL`, :data:`BUSY_MACHINE`), the figure ``measured`` (a phrase that reads
    after "measured"), and the ``remedy``."""

    name: str
    measured: str
    remedy: str

    def to_dict(self) -> dict[str, str]:
        """As JSON takes it."""
        return asdict(self)


def _realtime_remedy(account: Account) -> str:
    """What lets this account's loop nodes take SCHED_FIFO."""
    setup = (f"run `sudo ./dev realtime-setup {account.name}` once (a `{REALTIME_GROUP}` "
             f"group with rtprio {REALTIME_RTPRIO} in /etc/security/limits.d), then log in "
             "again")
    if account.uid == 0:
        return ("this root may not take SCHED_FIFO: it lacks CAP_SYS_NICE (a container? "
                "give it the capability, e.g. `docker run --cap-add SYS_NICE`) or the "
                "kernel's realtime budget is 0 (sched_rt_runtime_us, a cgroup's "
                "cpu.rt_runtime_us)")
    if account.in_group and not account.session_has_group:
        return (f"{account.name} is in the group `{REALTIME_GROUP}` but this login predates "
                f"it: log in again (then `ulimit -r` shows {REALTIME_RTPRIO})")
    if account.in_group and account.rtprio == 0:
        return (f"{account.name} is in the group `{REALTIME_GROUP}` and this login has it, "
                "but not its limit (`ulimit -r` says 0): the PAM service of this kind of "
                "login does not load pam_limits.so (/etc/pam.d), or "
                f"/{LIMITS_FILE} is missing: {setup}")
    if account.rtprio > 0:
        return (f"RLIMIT_RTPRIO is {account.rtprio}, under what the rig asks: {setup}; or "
                f"ask for less: the scenario key run.rt_priority at {account.rtprio} or under")
    return setup


def causes(scheduling: Mapping[str, Scheduling], window: HostWindow | None,
           rig_cores: float | None, lockstep_cmd: str, *,
           account: Account | None = None) -> list[Cause]:
    """The measured causes of a realtime run's missed timing, each with its remedy.

    ``scheduling``: what each process got (by name; the loop nodes' are judged); ``window``:
    the host over the run (None: not measured, no host cause judged); ``rig_cores``: the
    cores the rig's own processes used over it (None: not known, the busy machine not
    judged); ``lockstep_cmd``: the command that runs the same experiment deterministically
    with an injected delay, offered where the host is to blame; ``account``: the user the
    run ran as (default: this process's).
    """
    found: list[Cause] = []
    refused = {n: s for n, s in scheduling.items() if n in LOOP_NODES and not s.realtime}
    if refused:
        by_text: dict[str, list[str]] = {}
        for name, s in refused.items():
            by_text.setdefault(s.text(), []).append(name)
        got = "; ".join(f"{', '.join(names)} got {text}" for text, names in by_text.items())
        found.append(Cause(NO_REALTIME, got,
                           _realtime_remedy(account or Account.current())))
    if window is not None and window.steal_share > STEAL_SHARE:
        found.append(Cause(
            HOST_STEAL,
            f"steal {window.steal_share:.1%} of CPU time over {window.wall_s:.1f} s "
            f"(above {STEAL_SHARE:.0%}: the hypervisor ran other guests on these CPUs)",
            "a quieter host (a dedicated or less loaded VM; no priority inside this one "
            f"helps), or the same experiment deterministic: `{lockstep_cmd}`"))
    if window is not None and rig_cores is not None:
        other = window.other_cores(rig_cores)
        limit = OTHER_SHARE * window.cores
        if other > limit:
            found.append(Cause(
                BUSY_MACHINE,
                f"other processes used {other:.2f} cores of {window.cores} over "
                f"{window.wall_s:.1f} s (the rig {rig_cores:.2f}; above {limit:.2f})",
                "stop them (`top` shows which), or the same experiment deterministic: "
                f"`{lockstep_cmd}`"))
    return found


def format_causes(found: list[Cause], indent: str = "  ") -> str:
    """The lines a run prints under TIMING NOT MET: one a cause, its figure, its remedy."""
    if not found:
        return (f"{indent}cause: none of those measured (realtime priority, host steal, "
                "other processes' CPU); `forcerig doctor` looks at this machine again")
    return "\n".join(f"{indent}cause: {c.name}; measured {c.measured}; remedy: {c.remedy}"
                     for c in found)


def verdict(scheduling: Mapping[str, Scheduling], found: list[Cause]) -> str:
    """One line: how well a realtime run will keep time here, and what is in the way."""
    loop = [s for n, s in scheduling.items() if n in LOOP_NODES]
    paced = [s for n, s in scheduling.items() if n in PACED_NODES]  # the slice's, by design
    if loop and all(s.realtime for s in loop):
        head = "good (SCHED_FIFO)"
    elif loop and paced and all(s.realtime or s.slice_us for s in paced):
        head = "usable without priority (custom slices)"
    else:
        head = ("poor (neither SCHED_FIFO nor a custom slice: the default slice is longer "
                "than a period)")
    host = [c.name for c in found if c.name != NO_REALTIME]
    return f"realtime: {head}" + (f"; but {' and '.join(host)} now (see the remedies)"
                                  if host else "")


# -- forcerig doctor -------------------------------------------------------------------

@dataclass(frozen=True)
class Report:
    """What ``forcerig doctor`` found: the machine, the user, what each of the rig's
    processes would get, the host over a short sample, the causes and the verdict."""

    kernel: str
    cores: int
    account: Account
    cap_sys_nice: bool
    rt_runtime_us: int | None
    rt_period_us: int | None
    custom_slices: bool
    group_exists: bool
    limits_file: bool
    base_priority: int
    slice_us: int
    asks: dict[str, tuple[int, int]]
    scheduling: dict[str, Scheduling]
    window: HostWindow | None
    causes: list[Cause]
    verdict: str
    kernel_timing: KernelTiming | None = None

    def to_dict(self) -> dict[str, Any]:
        """As JSON takes it (``forcerig doctor --json``)."""
        return {
            "kernel": self.kernel, "cores": self.cores,
            "kernel_timing": None if self.kernel_timing is None else {
                **asdict(self.kernel_timing), "meaning": self.kernel_timing.lines()},
            "user": {"name": self.account.name, "uid": self.account.uid,
                     "in_realtime_group": self.account.in_group,
                     "session_has_realtime_group": self.account.session_has_group},
            "rlimit_rtprio": self.account.rtprio, "cap_sys_nice": self.cap_sys_nice,
            "sched_rt_runtime_us": self.rt_runtime_us,
            "sched_rt_period_us": self.rt_period_us,
            "custom_slices": self.custom_slices,
            "realtime_group": self.group_exists, "limits_file": self.limits_file,
            "rt_priority": self.base_priority, "rt_slice_us": self.slice_us,
            "processes": {n: {"asks_priority": self.asks[n][0], "asks_slice_us": self.asks[n][1],
                              "policy": s.policy, "priority": s.priority,
                              "slice_us": s.slice_us, "why": s.why, "text": s.text()}
                          for n, s in self.scheduling.items()},
            "sample": None if self.window is None else {
                **self.window.to_dict(), "other_cores": self.window.other_cores(0.0)},
            "causes": [c.to_dict() for c in self.causes],
            "verdict": self.verdict,
        }


def doctor_report(base_priority: int = DEFAULT_RT_PRIORITY,
                  slice_us: int = DEFAULT_SLICE_US, sample_s: float = 1.0,
                  lockstep_cmd: str = LOCKSTEP_CMD, proc: Path = PROC,
                  root: Path = Path("/")) -> Report:
    """Look at this machine as this user: what a realtime run would get, the host over
    ``sample_s`` seconds (0: not sampled), the causes that would fail it."""
    sched = _sched()
    stat = read_stat(proc)
    window = None
    if sample_s > 0:
        a = take_sample((), proc)
        time.sleep(sample_s)
        window, _ = measure(a, take_sample((), proc))
    try:
        status = (proc / "self" / "status").read_text()
    except OSError:
        status = ""
    scheduling = predict_rig(base_priority, slice_us)
    # this process only sleeps while it samples: the busy cores are all other processes'
    found = causes(scheduling, window, 0.0, lockstep_cmd)
    return Report(
        kernel=platform.release(), cores=cores_in(stat), account=Account.current(),
        cap_sys_nice=cap_sys_nice(status),
        rt_runtime_us=read_int(proc / "sys/kernel/sched_rt_runtime_us"),
        rt_period_us=read_int(proc / "sys/kernel/sched_rt_period_us"),
        custom_slices=sched.predict(0, sched.LOOP_SLICE_US).slice_us > 0,
        group_exists=group_exists(), limits_file=(root / LIMITS_FILE).is_file(),
        base_priority=base_priority, slice_us=slice_us, asks=rig_asks(base_priority, slice_us),
        scheduling=scheduling, window=window, causes=found,
        verdict=verdict(scheduling, found), kernel_timing=kernel_timing(proc))


def _group_line(r: Report) -> str:
    """What the group ``realtime`` is to this user."""
    a = r.account
    if r.cap_sys_nice and not a.in_group:
        return (f"{a.name} needs none (it has CAP_SYS_NICE)" if r.group_exists else
                f"no group `{REALTIME_GROUP}` here; {a.name} needs none (it has "
                "CAP_SYS_NICE)")
    if not r.group_exists:
        return (f"no group `{REALTIME_GROUP}` here (`sudo ./dev realtime-setup {a.name}` "
                "makes it)")
    if not a.in_group:
        return (f"{a.name} is not a member (`sudo ./dev realtime-setup {a.name}`, then log "
                "in again)")
    if not a.session_has_group:
        return f"{a.name} is a member, but this login predates it: log in again"
    return f"{a.name} is a member, and this login has it"


def format_report(r: Report) -> str:
    """``forcerig doctor``'s text."""
    a = r.account
    fifo_max = 99 if r.cap_sys_nice else a.rtprio
    lines = [
        "forcerig doctor: what a realtime run gets on this machine, as this user",
        f"  kernel          Linux {r.kernel}; custom slices (EEVDF, Linux >= 6.12): "
        + ("yes" if r.custom_slices else "no"),
        f"  cores           {r.cores}",
        *(f"  {head:15s} {line}" for head, line in zip(
            ("preemption", "idle", "steal"), r.kernel_timing.lines() if r.kernel_timing
            else [], strict=False)),
        f"  user            {a.name} (uid {a.uid})",
        f"  RLIMIT_RTPRIO   {a.rtprio}" + (" (no SCHED_FIFO without CAP_SYS_NICE)"
                                           if a.rtprio == 0 else ""),
        "  CAP_SYS_NICE    " + ("yes (any SCHED_FIFO priority)" if r.cap_sys_nice else "no"),
        f"  SCHED_FIFO      up to priority {fifo_max}" if fifo_max else
        "  SCHED_FIFO      refused",
        f"  rt throttling   {rt_throttle_text(r.rt_runtime_us, r.rt_period_us)}",
        f"  realtime group  {_group_line(r)}; /{LIMITS_FILE}: "
        + ("there" if r.limits_file else "not there"),
        f"what the rig's processes would get (run.rt_priority {r.base_priority}, "
        f"run.rt_slice_us {r.slice_us}):",
    ]
    width = max(len(s.text()) for s in r.scheduling.values())
    for name, s in r.scheduling.items():
        prio, sl = r.asks[name]
        asked = f"asks SCHED_FIFO {prio}" + (
            f", else a {sl} us slice" if sl else "" if name in LOOP_NODES
            else f", else gives way (nice {_sched().OFF_LOOP_NICE}, then SCHED_IDLE)")
        lines.append(f"  {name + ':':12s}{s.text():{width}s}  ({asked})")
    if r.window is None:
        lines.append("host: not sampled")
    else:
        w = r.window
        lines.append(f"host over {w.wall_s:.1f} s: steal {w.steal_share:.1%} of CPU time, "
                     f"other processes {w.other_cores(0.0):.2f} cores of {w.cores}")
    lines.append("causes a realtime run would miss its timing by:" if r.causes
                 else "causes: none found")
    if r.causes:
        lines.append(format_causes(r.causes))
    lines.append(r.verdict)
    return "\n".join(lines)


# -- ./dev realtime-setup ----------------------------------------------------------------

class RealtimeSetupError(Exception):
    """realtime_setup will not do it: the message says why and what to do instead."""


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold ``path``.lock as the shadow tools do (groupadd, usermod, vigr: a file made
    exclusively, holding the PID), so that none of them edits the file meanwhile."""
    lock = path.with_name(path.name + ".lock")
    try:
        fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise RealtimeSetupError(f"{lock} exists: another tool (groupadd, usermod, vigr) is "
                           f"editing {path}; try again when it is done, or remove the lock "
                           "if nothing is") from None
    try:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        yield
    finally:
        lock.unlink(missing_ok=True)


def _replace(path: Path, text: str) -> None:
    """Write ``path`` anew, atomically: the old one kept as ``path-`` (as the shadow tools
    keep /etc/group-), the new one with the old one's mode and owner, then renamed over."""
    st = path.stat()
    shutil.copy2(path, path.with_name(path.name + "-"))
    tmp = path.with_name(path.name + "+")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, st.st_mode & 0o7777)
    try:
        os.write(fd, text.encode())
        os.fchmod(fd, st.st_mode & 0o7777)
        if (st.st_uid, st.st_gid) != (os.geteuid(), os.getegid()):
            os.fchown(fd, st.st_uid, st.st_gid)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _fields(line: str) -> list[str]:
    return line.rstrip("\n").split(":")


def _with_member(lines: list[str], group: str, user: str) -> list[str] | None:
    """The lines of a group or gshadow file with ``user`` in ``group``'s members (the
    fourth field of both), or None when it is there already (or the group is not)."""
    out = list(lines)
    for i, line in enumerate(lines):
        f = _fields(line)
        if f[0] != group or len(f) < 4:
            continue
        members = [m for m in f[3].split(",") if m]
        if user in members:
            return None
        f[3] = ",".join([*members, user])
        out[i] = ":".join(f) + "\n"
        return out
    return None


def _login_defs(root: Path, key: str, default: int) -> int:
    """A number of ROOT/etc/login.defs (default where it is not set)."""
    try:
        for line in (root / "etc/login.defs").read_text().splitlines():
            f = line.split()
            if len(f) >= 2 and f[0] == key:
                return int(f[1])
    except (OSError, ValueError):
        pass
    return default


def _free_system_gid(root: Path, used: set[int]) -> int:
    """The highest free system gid (SYS_GID_MIN..SYS_GID_MAX of login.defs, as groupadd -r
    takes it), free in ROOT/etc/group and, for the machine itself, in its group database."""
    lo = _login_defs(root, "SYS_GID_MIN", 100)
    hi = _login_defs(root, "SYS_GID_MAX", 999)
    for gid in range(hi, lo - 1, -1):
        if gid in used:
            continue
        if _is_machine(root):
            try:
                grp.getgrgid(gid)
                continue
            except KeyError:
                pass
        return gid
    raise RealtimeSetupError(f"no free system gid in {lo}..{hi} of {root / 'etc/login.defs'}")


def _user_known(root: Path, user: str) -> bool:
    """``user`` has an account: in ROOT/etc/passwd, or (for the machine itself) in its
    user database (LDAP, ...)."""
    try:
        if any(_fields(line)[0] == user
               for line in (root / "etc/passwd").read_text().splitlines()):
            return True
    except OSError:
        pass
    if _is_machine(root):
        try:
            pwd.getpwnam(user)
            return True
        except KeyError:
            pass
    return False


def _pam_loads_limits(root: Path) -> bool:
    """Some PAM service of ROOT/etc/pam.d loads pam_limits.so (what applies limits.d)."""
    pam = root / "etc/pam.d"
    if not pam.is_dir():
        return False
    for f in pam.iterdir():
        try:
            text = f.read_text()
        except (OSError, UnicodeDecodeError):
            continue
        if any("pam_limits.so" in line and not line.lstrip().startswith("#")
               for line in text.splitlines()):
            return True
    return False


def _is_machine(root: Path) -> bool:
    """``root`` is this machine's own ``/`` (not a folder standing for it)."""
    return Path(root).resolve() == Path("/")


def refuse_unless_root(root: Path, user: str = "") -> None:
    """Refuse (:class:`RealtimeSetupError`) to edit this machine's /etc as anyone but root,
    before anything is read or written: the message names the command to run."""
    if _is_machine(root) and os.geteuid() != 0:
        raise RealtimeSetupError(f"realtime-setup writes /etc (the group `{REALTIME_GROUP}`, "
                           f"/{LIMITS_FILE}): run it as root: sudo ./dev realtime-setup "
                           f"{user or 'USER'}")


def realtime_setup(root: Path, user: str) -> list[str]:
    """Let ``user``'s processes take SCHED_FIFO up to priority 95, once for all: the group
    ``realtime`` (made if missing, a system group), ``user`` in it, and
    ROOT/etc/security/limits.d/95-forcerig-realtime.conf giving the group rtprio 95
    (pam_limits applies it at the next login). Returns what it did, a line a step;
    idempotent (a second run says each is there already).

    ``root`` is the machine's ``/`` (as root only) or a folder standing for it (tests):
    it edits ROOT/etc/group and, where there is one, ROOT/etc/gshadow itself, under the
    shadow tools' lock files, each atomically with a ``-`` backup.
    """
    root = Path(root)
    limits = root / LIMITS_FILE
    refuse_unless_root(root, user)
    if not _USER_NAME.fullmatch(user):
        raise RealtimeSetupError(f"{user!r} is not a user name")
    if not _user_known(root, user):
        raise RealtimeSetupError(f"no user {user!r} on this machine ({root / 'etc/passwd'}): "
                           "name an account that exists (the one that will run the rig)")
    group_file, gshadow = root / "etc/group", root / "etc/gshadow"
    if not group_file.is_file():
        raise RealtimeSetupError(f"no {group_file}")
    said: list[str] = []
    with contextlib.ExitStack() as held:
        held.enter_context(_locked(group_file))
        if gshadow.is_file():
            held.enter_context(_locked(gshadow))
        lines = group_file.read_text().splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            lines[-1] += "\n"
        entry = next((_fields(x) for x in lines if _fields(x)[0] == REALTIME_GROUP), None)
        if entry is None:
            if _is_machine(root) and group_exists():
                raise RealtimeSetupError(f"the group `{REALTIME_GROUP}` comes from this machine's "
                                   "directory (LDAP, ...), not /etc/group: add "
                                   f"{user} to it there")
            used = {int(f[2]) for f in map(_fields, lines) if len(f) > 2 and f[2].isdigit()}
            gid = _free_system_gid(root, used)
            _replace(group_file, "".join(lines) + f"{REALTIME_GROUP}:x:{gid}:{user}\n")
            said.append(f"group {REALTIME_GROUP}: made (gid {gid}), with {user} in it")
        else:
            new = _with_member(lines, REALTIME_GROUP, user)
            if new is None:
                said.append(f"group {REALTIME_GROUP}: there already (gid {entry[2]}), "
                            f"{user} in it already")
            else:
                _replace(group_file, "".join(new))
                said.append(f"group {REALTIME_GROUP}: there already (gid {entry[2]}); "
                            f"{user} added to it")
        if gshadow.is_file():
            sh = gshadow.read_text().splitlines(keepends=True)
            if sh and not sh[-1].endswith("\n"):
                sh[-1] += "\n"
            if not any(_fields(x)[0] == REALTIME_GROUP for x in sh):
                _replace(gshadow, "".join(sh) + f"{REALTIME_GROUP}:!::{user}\n")
                said.append(f"{gshadow}: {REALTIME_GROUP} entered, with {user}")
            elif (new_sh := _with_member(sh, REALTIME_GROUP, user)) is not None:
                _replace(gshadow, "".join(new_sh))
                said.append(f"{gshadow}: {user} added to {REALTIME_GROUP}")
    if limits.is_file() and limits.read_text() == LIMITS_TEXT:
        said.append(f"{limits}: there already (@{REALTIME_GROUP} - rtprio {REALTIME_RTPRIO})")
    else:
        was = limits.is_file()
        limits.parent.mkdir(parents=True, exist_ok=True)
        tmp = limits.with_name(limits.name + "+")
        tmp.write_text(LIMITS_TEXT)
        tmp.chmod(0o644)
        os.replace(tmp, limits)
        said.append(f"{limits}: {'rewritten (it differed)' if was else 'written'} "
                    f"(@{REALTIME_GROUP} - rtprio {REALTIME_RTPRIO})")
    if not _pam_loads_limits(root):
        said.append(f"warning: no PAM service in {root / 'etc/pam.d'} loads pam_limits.so: "
                    "the limit applies only to logins through one that does")
    said.append(f"{user} must log in again (a new login, not a new shell of this one) for "
                f"it to apply; then `ulimit -r` shows {REALTIME_RTPRIO} and `forcerig "
                "doctor` says SCHED_FIFO (a desktop's terminals may keep the old limit "
                "until every session of the user has ended)")
    return said


# -- run as a file -------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    """``python3 -I rig/launch/machine.py realtime-setup [USER] [--root DIR]`` (what ./dev
    realtime-setup runs, as root, without the venv) and ``... doctor [--json]`` (the
    report of ``forcerig doctor`` for a user without the venv). The forcerig command's
    parser is in rig/cli/doctor.py; this one is for the system's python3 alone."""
    p = argparse.ArgumentParser(prog="machine.py", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    rs = sub.add_parser("realtime-setup", help="let USER's processes take SCHED_FIFO (root)")
    rs.add_argument("user", nargs="?", help="the account (default: $SUDO_USER)")
    rs.add_argument("--root", default="/", help="the machine's / (default), or a folder "
                    "standing for it")
    dr = sub.add_parser("doctor", help="what a realtime run gets here, as this user")
    dr.add_argument("--json", action="store_true", help="machine-readable output")
    dr.add_argument("--sample", type=float, default=1.0, metavar="SECONDS",
                    help="how long to watch the host (default 1; 0: not at all)")
    args = p.parse_args(argv)
    if args.command == "doctor":
        r = doctor_report(sample_s=args.sample)
        print(json.dumps(r.to_dict(), indent=2) if args.json else format_report(r))
        return 0
    user = args.user or os.environ.get("SUDO_USER") or ""
    try:
        refuse_unless_root(Path(args.root), user)
        if not user:
            raise RealtimeSetupError("whose account? sudo ./dev realtime-setup USER (no USER given "
                               "and no $SUDO_USER: not run through sudo)")
        for line in realtime_setup(Path(args.root), user):
            print(f"[realtime-setup] {line}")
    except RealtimeSetupError as exc:
        print(f"realtime-setup: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
