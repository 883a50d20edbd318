"""The best CPU scheduling a process of the rig may have, asked for and said.

A realtime node must wake within a fraction of its 1 ms period on a shared 2-core machine.
Three levels, best first; a process takes the first the kernel grants it:

1. ``SCHED_FIFO`` at a priority (root, ``CAP_SYS_NICE``, or an RLIMIT_RTPRIO at least that
   high: ``./dev realtime-setup`` grants the last to a group of users);
2. the fair scheduler with a short **custom slice** (EEVDF, Linux >= 6.12): a normal task may
   ask, unprivileged, for a shorter time slice with ``sched_setattr(SCHED_OTHER,
   sched_runtime=SLICE)``; the kernel then lets it preempt sooner when it wakes (it is
   eligible with an earlier virtual deadline), which is what a task that sleeps most of each
   period and must run on time needs. The kernel clamps the slice to [100 us, 100 ms];
3. the fair scheduler with its default slice (~0.7-3 ms: longer than a period).

Each process also asks for a 1 us timer slack (``PR_SET_TIMERSLACK``, unprivileged), so
that its sleeps end at their deadlines. The scheduling is per thread and inherited by the
threads a thread creates afterwards: a node asks before it opens its Zenoh session, so that
Zenoh's threads share it.

Which processes get a slice is measured, not guessed (``bus.node.loop_scheduling`` says
how): the plant, which the wall clock paces, does; the sensor and the controller, which it
wakes every step, do not (with theirs they preempted it right after it published), and
neither does the recorder (with it on every process the loop got worse, not better). What is
off the loop (the recorder, the bus process) and gets no SCHED_FIFO is instead given a
higher nice value (:data:`OFF_LOOP_NICE`): any user may lower a task's own priority, and
the fair scheduler then lets the loop's nodes run first when the two CPUs are contended.
Where the kernel groups tasks by session (``CONFIG_SCHED_AUTOGROUP``, on here: every node
runs in a session of its own), a nice value weighs only inside its session's group, so a
process that leads its own session (the bus process) sets its group's nice too
(``/proc/self/autogroup``); the recorder's threads share the orchestrator's session with
the user's shell, whose group it leaves alone, so there their nice weighs only against
the orchestrator's own thread.
"""

from __future__ import annotations

import ctypes
import os
import platform
import re
import resource
import threading
from dataclasses import dataclass
from typing import Final

PR_SET_TIMERSLACK: Final = 29
TIMER_SLACK_NS: Final = 1000
#: The custom slice the rig's loop nodes ask for without realtime priority: the shortest
#: the kernel grants (EEVDF clamps a slice to at least 100 us).
LOOP_SLICE_US: Final = 100
#: sched_setattr / sched_getattr by machine (asm-generic numbers elsewhere)
_SYSCALLS: Final = {"x86_64": (314, 315), "i686": (351, 352), "aarch64": (274, 275),
                    "armv7l": (380, 381), "riscv64": (274, 275), "ppc64le": (355, 356),
                    "s390x": (345, 346)}
#: The nice value of what is off the loop (recorder, bus process) without SCHED_FIFO:
#: its weight is then ~1/10 of a loop node's (the kernel's table: 110 against 1024).
OFF_LOOP_NICE: Final = 10


class _SchedAttr(ctypes.Structure):
    """``struct sched_attr`` of sched_setattr(2), the 56-byte version."""

    _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32),
                ("sched_flags", ctypes.c_uint64), ("sched_nice", ctypes.c_int32),
                ("sched_priority", ctypes.c_uint32), ("sched_runtime", ctypes.c_uint64),
                ("sched_deadline", ctypes.c_uint64), ("sched_period", ctypes.c_uint64),
                ("sched_util_min", ctypes.c_uint32), ("sched_util_max", ctypes.c_uint32)]


@dataclass(frozen=True)
class Scheduling:
    """What one process was granted (or, from :func:`predict`, would be).

    ``policy`` is ``"fifo"`` or ``"fair"``; ``priority`` the SCHED_FIFO priority (0 for
    fair); ``slice_us`` the custom slice (0: the kernel's default); ``why`` says, for less
    than SCHED_FIFO, why not: the refusal, the kernel without custom slices, or that
    nothing more was asked.
    """

    policy: str
    priority: int = 0
    slice_us: int = 0
    why: str = ""
    timer_slack_ns: int = 0
    nice: int = 0

    @property
    def realtime(self) -> bool:
        """SCHED_FIFO was granted."""
        return self.policy == "fifo"

    def text(self) -> str:
        """One line a run's header and its log carry: ``SCHED_FIFO 50``, ``fair, slice 100 us
        (no realtime priority)``, ``fair (no realtime priority; ...)``."""
        if self.realtime:
            return f"SCHED_FIFO {self.priority}"
        head = f"fair, slice {self.slice_us} us" if self.slice_us else "fair"
        if self.nice:
            head += f", nice {self.nice}"
        return f"{head} ({self.why})" if self.why else head


    @classmethod
    def parse(cls, text: str) -> Scheduling:
        """The inverse of :meth:`text` (what a log or a run's header says)."""
        m = _TEXT.fullmatch(text.strip())
        if m is None:
            raise ValueError(f"not a scheduling: {text!r}")
        if m["fifo"]:
            return cls("fifo", int(m["fifo"]))
        return cls("fair", 0, int(m["slice"] or 0), m["why"] or "", 0, int(m["nice"] or 0))


_TEXT: Final = re.compile(r"SCHED_FIFO (?P<fifo>\d+)|fair(?:, slice (?P<slice>\d+) us)?"
                          r"(?:, nice (?P<nice>-?\d+))?(?: \((?P<why>.*)\))?")


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def set_timer_slack(ns: int = TIMER_SLACK_NS) -> int:
    """This thread's timer slack, ns; returns what it is now (0 where prctl failed)."""
    try:
        if _libc().prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) == 0:
            return ns
    except (OSError, AttributeError):
        pass
    return 0


def _setattr_calls() -> tuple[int, int] | None:
    return _SYSCALLS.get(platform.machine()) if os.uname().sysname == "Linux" else None


def set_slice(slice_us: int) -> int:
    """Ask for a custom EEVDF slice for this thread (policy SCHED_OTHER); returns the slice
    the kernel now reports, us (0: refused, or a kernel without custom slices, which
    accepts the call and ignores the runtime)."""
    calls = _setattr_calls()
    if calls is None:
        return 0
    libc = _libc()
    attr = _SchedAttr(size=ctypes.sizeof(_SchedAttr), sched_policy=os.SCHED_OTHER,
                      sched_runtime=slice_us * 1000)
    if libc.syscall(calls[0], 0, ctypes.byref(attr), 0) != 0:
        return 0
    got = _SchedAttr()
    if libc.syscall(calls[1], 0, ctypes.byref(got), ctypes.sizeof(_SchedAttr), 0) != 0:
        return 0
    if got.sched_policy != os.SCHED_OTHER:
        return 0
    return round(got.sched_runtime / 1000) if got.sched_runtime == slice_us * 1000 else 0


def _fifo(priority: int) -> str:
    """Ask for SCHED_FIFO at ``priority`` for this thread; "" when granted, else why not."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return ""
    except PermissionError:
        limit = rtprio_limit()
        return ("no realtime priority" if limit == 0 else
                f"no realtime priority: RLIMIT_RTPRIO {limit} < {priority}")
    except (OSError, AttributeError) as exc:
        return f"no realtime priority ({type(exc).__name__}: {exc})"


def rtprio_limit() -> int:
    """This process's soft RLIMIT_RTPRIO: the highest SCHED_FIFO priority it may take
    without CAP_SYS_NICE (0: none)."""
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (AttributeError, ValueError, OSError):
        return 0
    return 99 if soft == resource.RLIM_INFINITY else int(soft)


def best(priority: int, slice_us: int, nice: int = 0) -> Scheduling:
    """Take the best scheduling this thread may have: SCHED_FIFO at ``priority`` (0: not
    asked), else the fair scheduler with a ``slice_us`` slice (0: not asked), else the
    default; at the fair scheduler, a ``nice`` value above this thread's own is taken too
    (what is off the loop). Also sets a 1 us timer slack. Call it before the threads that
    should share it are created."""
    slack = set_timer_slack()
    why = ""
    if priority > 0:
        why = _fifo(priority)
        if not why:
            return Scheduling("fifo", priority, 0, "", slack)
    niced = lower_priority(0, nice) if nice > 0 else 0
    if niced and os.getsid(0) == os.getpid():  # its session is its own: so is its group
        _autogroup_nice(nice)
    if slice_us > 0:
        got = set_slice(slice_us)
        if got:
            return Scheduling("fair", 0, got, why, slack, niced)
        why = "; ".join(w for w in (why, "this kernel has no custom slices (Linux < 6.12)")
                        if w)
    return Scheduling("fair", 0, 0, why, slack, niced)


def lower_priority(tid: int, nice: int) -> int:
    """Raise the nice value of thread ``tid`` (0: this one) to ``nice`` if it is lower;
    returns the nice value it has now (0 where it could not be read). Unprivileged: any
    user may lower the priority of their own threads (raising it back is privileged)."""
    try:
        now = os.getpriority(os.PRIO_PROCESS, tid)
        if now < nice:
            os.setpriority(os.PRIO_PROCESS, tid, nice)  # on Linux: that thread alone
        return os.getpriority(os.PRIO_PROCESS, tid)
    except OSError:
        return 0


def _autogroup_nice(nice: int) -> None:
    """This session's scheduling group (autogroup) at ``nice``, where the kernel has them."""
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
    except OSError:
        pass


def drop_realtime() -> None:
    """Back to the fair scheduler with the default slice (the orchestrator's thread, once
    the recorder's threads have inherited what it held)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError, AttributeError):
        pass
    calls = _setattr_calls()
    if calls is not None:
        attr = _SchedAttr(size=ctypes.sizeof(_SchedAttr), sched_policy=os.SCHED_OTHER)
        _libc().syscall(calls[0], 0, ctypes.byref(attr), 0)


def predict(priority: int, slice_us: int, nice: int = 0) -> Scheduling:
    """What :func:`best` would grant a process of this user here, found in a thread that is
    thrown away (scheduling is per thread): this process keeps what it has."""
    out: list[Scheduling] = []
    t = threading.Thread(target=lambda: out.append(best(priority, slice_us, nice)),
                         name="sched-probe")
    t.start()
    t.join()
    return out[0]
