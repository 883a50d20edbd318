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

Which processes get a slice is measured, not guessed (``bus.runtime.node.loop_scheduling`` says
how): the plant, which the wall clock paces, does; the sensor and the controller, which it
wakes every step, do not (with theirs they preempted it right after it published), and
neither does the recorder (with it on every process the loop got worse, not better).

What is off the loop (the recorder's threads, the bus process) and gets no SCHED_FIFO
**gives way** (:func:`give_way`): a higher nice value (:data:`OFF_LOOP_NICE`), then the
``SCHED_IDLE`` policy, which any user may take for their own threads (leaving it again is
what is privileged). A task of SCHED_IDLE weighs 3 where a nice-0 task weighs 1024, and a
normal task that wakes preempts it at once. Measured as a plain user (the demo, 10 runs
each, steal 0.01%): with nice 10 alone, 3 of 10 demos kept their timing; with SCHED_IDLE, 8.

Both weigh only inside the task's scheduling group. Where the kernel groups tasks by
session (``CONFIG_SCHED_AUTOGROUP``), every session is a group as heavy as any other, so
the orchestrator starts the rig's processes in its own session (in process groups of their
own): the rig is then one group, in which the plant, the nodes and what gives way weigh as
said. (In a session each, the recorder's group took the plant's CPU for 1-2.5 ms at a
time, nice 10 or not: a kernel trace of sched_switch showed it.)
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
    idle: bool = False  # SCHED_IDLE: what is off the loop gives way (:func:`give_way`)

    @property
    def realtime(self) -> bool:
        """SCHED_FIFO was granted."""
        return self.policy == "fifo"

    def text(self) -> str:
        """One line a run's header and its log carry: ``SCHED_FIFO 50``, ``fair, slice 100 us
        (no realtime priority)``, ``SCHED_IDLE, nice 10 (no realtime priority)``, ``fair
        (no realtime priority; ...)``."""
        if self.realtime:
            return f"SCHED_FIFO {self.priority}"
        head = "SCHED_IDLE" if self.idle else "fair"
        if self.slice_us:
            head += f", slice {self.slice_us} us"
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
        return cls("fair", 0, int(m["slice"] or 0), m["why"] or "", 0, int(m["nice"] or 0),
                   m["policy"] == "SCHED_IDLE")


_TEXT: Final = re.compile(r"SCHED_FIFO (?P<fifo>\d+)|(?P<policy>fair|SCHED_IDLE)"
                          r"(?:, slice (?P<slice>\d+) us)?"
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
    default; without SCHED_FIFO, a ``nice`` above 0 marks what is off the loop, which gives
    way instead (:func:`give_way`: that nice, then SCHED_IDLE). Also sets a 1 us timer
    slack. Call it before the threads that should share it are created."""
    slack = set_timer_slack()
    why = ""
    if priority > 0:
        why = _fifo(priority)
        if not why:
            return Scheduling("fifo", priority, 0, "", slack)
    niced, idle = give_way(0, nice) if nice > 0 else (0, False)
    if slice_us > 0 and not idle:
        got = set_slice(slice_us)
        if got:
            return Scheduling("fair", 0, got, why, slack, niced)
        why = "; ".join(w for w in (why, "this kernel has no custom slices (Linux < 6.12)")
                        if w)
    return Scheduling("fair", 0, 0, why, slack, niced, idle)


def give_way(tid: int, nice: int = OFF_LOOP_NICE) -> tuple[int, bool]:
    """Thread ``tid`` (0: this one), which is off the loop, gives way to the loop's: nice
    ``nice`` (:func:`lower_priority`), then SCHED_IDLE. Returns (its nice now, whether it
    is SCHED_IDLE). Unprivileged, and one way: an unprivileged thread cannot leave
    SCHED_IDLE, so only threads that stay off the loop for good are given it."""
    niced = lower_priority(tid, nice)
    try:
        os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        return niced, os.sched_getscheduler(tid) == os.SCHED_IDLE
    except (OSError, AttributeError):  # not Linux, or a thread already gone
        return niced, False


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
