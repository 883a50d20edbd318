"""bus.timing.sched: each process takes the best scheduling it may have, and says what it got."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from forcerig.bus.timing import sched
from forcerig.bus.timing.sched import Scheduling

# a child without CAP_SYS_NICE (dropped from its bounding set before exec: root's children
# then lack it too) and with RLIMIT_RTPRIO 0: exactly a plain user's scheduling privileges
AS_PLAIN_USER = """
import ctypes, json, os, resource, sys
libc = ctypes.CDLL(None, use_errno=True)
if os.geteuid() == 0:
    assert libc.prctl(24, 23, 0, 0, 0) == 0  # PR_CAPBSET_DROP, CAP_SYS_NICE
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
os.execv(sys.executable, [sys.executable, "-c", sys.argv[1]])
"""
BEST = """
import json
from forcerig.bus.timing import sched
g = sched.best(50, 100)
print(json.dumps([g.policy, g.priority, g.slice_us, g.why, g.text(), sched.set_slice(100)]))
"""


def test_each_level_says_what_it_got_and_why_not_better() -> None:
    assert Scheduling("fifo", 50).text() == "SCHED_FIFO 50"
    assert Scheduling("fair", 0, 100, "no realtime priority").text() == \
        "fair, slice 100 us (no realtime priority)"
    assert Scheduling("fair", 0, 0, "no realtime priority").text() == \
        "fair (no realtime priority)"
    assert Scheduling("fair").text() == "fair"
    assert Scheduling("fifo", 45).realtime and not Scheduling("fair", 0, 100).realtime


def test_a_plain_user_gets_the_fair_scheduler_with_a_slice_where_the_kernel_has_them() -> None:
    r = subprocess.run([sys.executable, "-c", AS_PLAIN_USER, BEST], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    policy, prio, slice_us, why, text, slices_here = json.loads(r.stdout)
    assert (policy, prio) == ("fair", 0)
    assert why.startswith("no realtime priority")
    if slices_here:  # this kernel has custom slices (Linux >= 6.12): the short one is held
        assert slice_us == 100 and text == "fair, slice 100 us (no realtime priority)"
    else:
        assert slice_us == 0 and "no custom slices" in why


def test_predict_leaves_the_calling_thread_as_it_was() -> None:
    before = os.sched_getscheduler(0)
    got = sched.predict(0, 100)
    assert os.sched_getscheduler(0) == before
    assert got.policy == "fair" and got.slice_us in (0, 100)


@pytest.mark.skipif(sched.predict(1, 0).policy != "fifo", reason="no SCHED_FIFO for this user")
def test_with_the_privilege_a_node_gets_sched_fifo() -> None:
    got = sched.predict(10, 100)
    assert got.text() == "SCHED_FIFO 10" and got.slice_us == 0


def test_what_is_off_the_loop_gives_way_without_realtime_priority() -> None:
    """The recorder and the bus process, refused SCHED_FIFO, take a higher nice value and
    then SCHED_IDLE (any user may): a thread of their own, not the caller's."""
    code = BEST.replace("g = sched.best(50, 100)", "g = sched.best(50, 0, sched.OFF_LOOP_NICE)")
    code = code.replace("sched.set_slice(100)",
                        "[os.getpriority(os.PRIO_PROCESS, 0), os.sched_getscheduler(0)]")
    r = subprocess.run([sys.executable, "-c", AS_PLAIN_USER, "import os\n" + code],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    policy, _prio, slice_us, _why, text, (nice_now, policy_now) = json.loads(r.stdout)
    assert (policy, slice_us, nice_now) == ("fair", 0, sched.OFF_LOOP_NICE)
    assert policy_now == os.SCHED_IDLE
    assert text == f"SCHED_IDLE, nice {sched.OFF_LOOP_NICE} (no realtime priority)"
    assert Scheduling.parse(text) == Scheduling("fair", 0, 0, "no realtime priority", 0,
                                                sched.OFF_LOOP_NICE, True)


def test_give_way_leaves_other_threads_as_they_were() -> None:
    """give_way is per thread: the thread it names gives way, its caller does not."""
    import threading

    got: list[tuple[int, bool]] = []
    tids: list[int] = []

    def off_loop() -> None:
        tids.append(threading.get_native_id())
        got.append(sched.give_way(0))

    before = (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))
    t = threading.Thread(target=off_loop)
    t.start()
    t.join()
    assert got == [(sched.OFF_LOOP_NICE, True)]
    assert (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)) == before
