"""rig/launch/machine.py: the host over a window, the causes of a missed timing with their
remedies, ``forcerig doctor`` and ``./dev realtime-setup``.

Fast and without a rig: /proc is fed as fake texts and folders, the realtime set-up
writes into a temporary root (``tmp_path`` with its own etc/group, etc/gshadow,
etc/passwd), never this machine's /etc; the one test that runs ``./dev realtime-setup``
against the real / runs it as a user who cannot write there.
"""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from forcerig.bus.timing.sched import LOOP_SLICE_US, Scheduling
from forcerig.rig.launch import machine
from forcerig.rig.launch.machine import (
    BUSY_MACHINE,
    HOST_STEAL,
    NO_REALTIME,
    Account,
    CpuTimes,
    HostSample,
    HostWindow,
    RealtimeSetupError,
)

ROOT = Path(__file__).resolve().parents[1]
FORCERIG = Path(sys.executable).with_name("forcerig")
LOCKSTEP = "forcerig run III-2 --clock lockstep --link command.delay=2ms"

STAT = """\
cpu  8645 10 2523 41598 257 3 161 25 0 0
cpu0 4300 5 1260 20800 130 1 80 12 0 0
cpu1 4345 5 1263 20798 127 2 81 13 0 0
intr 1234 0 0
ctxt 99
btime 1700000000
"""
FIFO = {n: Scheduling("fifo", p) for n, p in
        [("plant", 50), ("sensor", 45), ("controller", 45), ("bus", 48), ("recorder", 47)]}
SLICED = {n: Scheduling("fair", 0, 100 if n in machine.LOOP_NODES else 0,
                        "no realtime priority") for n in FIFO}
PLAIN = Account("alice", 1000)
QUIET = HostWindow(wall_s=10.0, steal_share=0.002, busy_cores=1.4, cores=2)


# -- /proc ---------------------------------------------------------------------------

def test_cpu_line_parsed_and_summed() -> None:
    t = CpuTimes.parse(STAT)
    assert t == CpuTimes(8645, 10, 2523, 41598, 257, 3, 161, 25)
    assert t.total == 8645 + 10 + 2523 + 41598 + 257 + 3 + 161 + 25
    assert t.busy == 8645 + 10 + 2523 + 3 + 161  # not idle, iowait, steal
    assert machine.cores_in(STAT) == 2
    # an old kernel's shorter line: the missing fields count 0
    assert CpuTimes.parse("cpu  1 2 3 4\n").steal == 0
    with pytest.raises(ValueError, match="no 'cpu' line"):
        CpuTimes.parse("intr 1\n")


def test_window_gives_steal_share_and_busy_cores() -> None:
    a = CpuTimes(1000, 0, 200, 5000, 0, 0, 0, 0)
    # 2 s on 2 cores at USER_HZ 100: 400 jiffies; 150 busy, 20 stolen, 230 idle
    b = CpuTimes(1120, 0, 230, 5230, 0, 0, 0, 20)
    w = HostWindow.between(a, b, 2.0, 2, hz=100)
    assert w.steal_share == pytest.approx(20 / 400)
    assert w.busy_cores == pytest.approx(150 / 100 / 2.0)
    assert w.other_cores(0.5) == pytest.approx(0.25)
    assert w.other_cores(5.0) == 0.0  # never below nothing
    with pytest.raises(ValueError, match="later"):
        HostWindow.between(a, b, 0.0, 2)


def test_pid_stat_read_past_a_name_with_spaces_and_parentheses(tmp_path: Path) -> None:
    # fields 14 and 15 (utime, stime) = 250 and 50 jiffies: 3 s at 100 Hz
    line = "4242 (py (x) y) S 1 4242 4242 0 -1 4194560 900 0 0 0 250 50 7 8 20 0 9 0 1\n"
    assert machine.pid_cpu_seconds(line, hz=100) == pytest.approx(3.0)
    (tmp_path / "4242").mkdir()
    (tmp_path / "4242" / "stat").write_text(line)
    # a PID that is gone is left out, not an error
    assert machine.read_pid_cpu([4242, 999999], tmp_path, hz=100) == {4242: pytest.approx(3.0)}


def test_rig_cores_over_a_window_count_a_process_started_within_it() -> None:
    before = {10: 1.0, 11: 2.0}
    after = {10: 2.5, 11: 2.5, 12: 1.0}  # 12 started in the window
    assert machine.cores_used(before, after, 2.0) == pytest.approx((1.5 + 0.5 + 1.0) / 2)


def test_samples_from_a_fake_proc_give_the_window_and_the_rigs_cores(tmp_path: Path) -> None:
    (tmp_path / "stat").write_text(STAT)
    (tmp_path / "77").mkdir()
    (tmp_path / "77" / "stat").write_text("77 (plant) S " + "0 " * 10 + "100 0 0 0\n")
    s = machine.take_sample([77], tmp_path)
    assert s.cores == 2 and s.cpu == CpuTimes.parse(STAT)
    assert s.pid_cpu[77] == pytest.approx(100 / machine.CLK_TCK)
    a = HostSample(0.0, CpuTimes(0, 0, 0, 0, 0, 0, 0, 0), 2, {77: 0.0})
    b = HostSample(1.0, CpuTimes(120, 0, 0, 60, 0, 0, 0, 20), 2, {77: 0.9})
    w, rig = machine.measure(a, b, hz=100)
    assert (w.steal_share, w.busy_cores, rig) == (pytest.approx(0.1), pytest.approx(1.2),
                                                  pytest.approx(0.9))
    assert w.other_cores(rig) == pytest.approx(0.3)


def test_cap_sys_nice_is_bit_23_of_capeff() -> None:
    assert machine.cap_sys_nice("Name:\tx\nCapEff:\t000001fffeffffff\n")
    assert not machine.cap_sys_nice("CapEff:\t0000000000000000\n")
    assert not machine.cap_sys_nice("CapEff:\t" + format((1 << 41) - 1 - (1 << 23), "016x"))
    assert not machine.cap_sys_nice("")


def test_rt_throttling_said() -> None:
    assert "95% of each 1000 ms" in machine.rt_throttle_text(950000, 1000000)
    assert "off" in machine.rt_throttle_text(-1, 1000000)
    assert "no throttling" in machine.rt_throttle_text(1000000, 1000000)
    assert "refused" in machine.rt_throttle_text(0, 1000000)
    assert "not known" in machine.rt_throttle_text(None, None)


# -- the rig's processes, as their sources ask -------------------------------------------

def _calls(path: Path, func: str) -> list[tuple[str, ast.Call]]:
    """Each call of ``func`` in a source file, with the function it is in."""
    tree = ast.parse(path.read_text())
    out = []
    for fn in ast.walk(tree):
        if isinstance(fn, ast.FunctionDef):
            for node in ast.walk(fn):
                if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                        and node.func.id == func):
                    out.append((fn.name, node))
    return out


def test_the_table_of_processes_is_what_their_sources_ask() -> None:
    """RIG_PROCESSES against plant/, sensor/, controller/ and the orchestrator: a node that
    moves its priority moves doctor's prediction, or this fails."""
    table = {p.name: p for p in machine.RIG_PROCESSES}
    for name in ("plant", "sensor", "controller"):
        calls = _calls(ROOT / name / "node.py", "loop_scheduling")
        assert len(calls) == 1, name
        below = calls[0][1].args[1]
        assert isinstance(below, ast.Constant) and below.value == table[name].below, name
        assert table[name].loop
        paced = {k.arg: k.value for k in calls[0][1].keywords}.get("paced")
        assert (isinstance(paced, ast.Constant) and paced.value is True) == table[name].paced
    orch = ROOT / "rig/launch/orchestrator.py"
    consts = {t.id: n.value.value for n in ast.parse(orch.read_text()).body
              if isinstance(n, ast.Assign) and isinstance(n.value, ast.Constant)
              for t in n.targets if isinstance(t, ast.Name)}
    seen = {}
    for fn, call in _calls(orch, "node_priority"):
        arg = call.args[2]
        seen[fn] = arg.value if isinstance(arg, ast.Constant) else consts[arg.id]
    assert seen["_recorder_priority"] == table["recorder"].below
    assert seen["_start_bus"] == table["bus"].below
    assert not table["recorder"].loop and not table["bus"].loop
    from forcerig.bus.config import RunCfg

    assert RunCfg().rt_priority == machine.DEFAULT_RT_PRIORITY
    assert RunCfg().rt_slice_us == machine.DEFAULT_SLICE_US == LOOP_SLICE_US


def test_rig_asks_priorities_below_the_base_never_under_one() -> None:
    asks = machine.rig_asks(50, 100)
    assert asks == {"plant": (50, 100), "sensor": (45, 0), "controller": (45, 0),
                    "bus": (48, 0), "recorder": (47, 0)}
    assert machine.rig_asks(3, 100)["sensor"] == (1, 0)
    assert machine.rig_asks(0, 0)["plant"] == (0, 0)


# -- causes -------------------------------------------------------------------------------

def test_no_cause_with_fifo_on_a_quiet_host() -> None:
    assert machine.causes(FIFO, QUIET, 1.3, LOCKSTEP, account=PLAIN) == []
    assert "none of those measured" in machine.format_causes([])


def test_no_realtime_priority_names_the_nodes_and_realtime_setup() -> None:
    (c,) = machine.causes(SLICED, QUIET, 1.3, LOCKSTEP, account=PLAIN)
    assert c.name == NO_REALTIME
    assert c.measured == ("plant, sensor, controller got fair, slice 100 us (no realtime "
                          "priority)")
    assert "sudo ./dev realtime-setup alice" in c.remedy and "log in again" in c.remedy
    # only the loop nodes count: the recorder alone without SCHED_FIFO is no cause
    mixed = {**FIFO, "recorder": Scheduling("fair", 0, 0, "no realtime priority")}
    assert machine.causes(mixed, None, None, LOCKSTEP, account=PLAIN) == []
    # two different refusals are said apart
    two = {**SLICED, "sensor": Scheduling("fair", 0, 0, "x")}
    (c,) = machine.causes(two, None, None, LOCKSTEP, account=PLAIN)
    assert "plant, controller got fair, slice 100 us" in c.measured
    assert "sensor got fair (x)" in c.measured


def test_the_realtime_remedy_fits_the_account() -> None:
    def remedy(a: Account) -> str:
        return machine.causes(SLICED, None, None, LOCKSTEP, account=a)[0].remedy

    assert "CAP_SYS_NICE" in remedy(Account("root", 0))
    stale = remedy(Account("bob", 1001, 0, in_group=True, session_has_group=False))
    assert "bob is in the group `realtime`" in stale and "log in again" in stale
    unlimited = remedy(Account("dan", 1003, 0, in_group=True, session_has_group=True))
    assert "pam_limits.so" in unlimited and "sudo ./dev realtime-setup dan" in unlimited
    low = remedy(Account("carol", 1002, 40, in_group=False))
    assert "RLIMIT_RTPRIO is 40" in low and "run.rt_priority at 40 or under" in low
    assert "sudo ./dev realtime-setup carol" in low


def test_host_steal_over_its_threshold_offers_the_lockstep_command() -> None:
    steal = HostWindow(10.0, 0.042, 1.4, 2)
    (c,) = machine.causes(FIFO, steal, 1.3, LOCKSTEP, account=PLAIN)
    assert c.name == HOST_STEAL
    assert c.measured.startswith("steal 4.2% of CPU time over 10.0 s")
    assert f"`{LOCKSTEP}`" in c.remedy and "quieter host" in c.remedy
    at = HostWindow(10.0, machine.STEAL_SHARE, 1.4, 2)  # at the threshold: not yet
    assert machine.causes(FIFO, at, 1.3, LOCKSTEP, account=PLAIN) == []


def test_busy_machine_is_the_other_processes_cores() -> None:
    busy = HostWindow(10.0, 0.0, 2.0, 2)
    (c,) = machine.causes(FIFO, busy, 1.2, LOCKSTEP, account=PLAIN)
    assert c.name == BUSY_MACHINE
    assert c.measured.startswith("other processes used 0.80 cores of 2")
    assert f"`{LOCKSTEP}`" in c.remedy and "stop them" in c.remedy
    # the same busy cores, all the rig's own: no cause; the rig's not known: not judged
    assert machine.causes(FIFO, busy, 1.9, LOCKSTEP, account=PLAIN) == []
    assert machine.causes(FIFO, busy, None, LOCKSTEP, account=PLAIN) == []
    # the threshold scales with the machine: 0.8 of 8 cores is not busy
    assert machine.causes(FIFO, HostWindow(10.0, 0.0, 2.0, 8), 1.2, LOCKSTEP,
                          account=PLAIN) == []


def test_format_causes_one_line_each_with_figure_and_remedy() -> None:
    found = machine.causes(SLICED, HostWindow(5.0, 0.05, 2.0, 2), 1.0, LOCKSTEP,
                           account=PLAIN)
    assert [c.name for c in found] == [NO_REALTIME, HOST_STEAL, BUSY_MACHINE]
    lines = machine.format_causes(found).splitlines()
    assert len(lines) == 3
    assert lines[1] == (f"  cause: host steal; measured {found[1].measured}; remedy: "
                        f"{found[1].remedy}")
    assert all(x.startswith("  cause: ") and "; measured " in x and "; remedy: " in x
               for x in lines)


def test_verdict_levels() -> None:
    assert machine.verdict(FIFO, []) == "realtime: good (SCHED_FIFO)"
    assert machine.verdict(SLICED, []) == "realtime: usable without priority (custom slices)"
    # what the rig asks for, as a plain user gets it: the slice for the paced plant alone
    rig = {n: Scheduling("fair", 0, 100 if n in machine.PACED_NODES else 0,
                         "no realtime priority", 0, 0 if n in machine.LOOP_NODES else 10,
                         n not in machine.LOOP_NODES) for n in FIFO}
    assert machine.verdict(rig, []) == "realtime: usable without priority (custom slices)"
    plain = {n: Scheduling("fair", 0, 0, "no") for n in FIFO}
    assert machine.verdict(plain, []).startswith("realtime: poor")
    steal = machine.causes(FIFO, HostWindow(1.0, 0.1, 0.1, 2), 0.0, LOCKSTEP, account=PLAIN)
    assert machine.verdict(FIFO, steal) == ("realtime: good (SCHED_FIFO); but host steal now "
                                            "(see the remedies)")


# -- forcerig doctor ------------------------------------------------------------------

def _doctor(*args: str, plain: bool = False) -> subprocess.CompletedProcess[str]:
    """``forcerig doctor`` in a child; ``plain``: with a plain user's scheduling privileges
    (no CAP_SYS_NICE, RLIMIT_RTPRIO 0), whoever runs the tests."""
    cmd = [str(FORCERIG), "doctor", *args]
    if plain:
        drop = ("import ctypes, os, resource, sys\n"
                "if os.geteuid() == 0:\n"
                "    assert ctypes.CDLL(None).prctl(24, 23, 0, 0, 0) == 0  # CAP_SYS_NICE\n"
                "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
                "os.execv(sys.argv[1], sys.argv[1:])\n")
        cmd = [sys.executable, "-c", drop, *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def test_doctor_says_what_the_plant_gets_and_exits_0() -> None:
    p = _doctor("--sample", "0.2")
    assert p.returncode == 0, p.stderr
    plant = next(x for x in p.stdout.splitlines() if x.lstrip().startswith("plant:"))
    assert "SCHED_FIFO 50" in plant or "fair" in plant
    for word in ("kernel", "cores", "RLIMIT_RTPRIO", "CAP_SYS_NICE", "rt throttling",
                 "host over 0.2 s: steal"):
        assert word in p.stdout
    assert p.stdout.splitlines()[-1].startswith("realtime: ")


def test_doctor_as_a_plain_user_names_the_remedy() -> None:
    p = _doctor("--sample", "0", plain=True)
    assert p.returncode == 0, p.stderr
    assert "CAP_SYS_NICE    no" in p.stdout
    assert "slice 100 us (no realtime priority)" in p.stdout or "fair (" in p.stdout
    assert "cause: no realtime priority" in p.stdout
    assert "sudo ./dev realtime-setup " in p.stdout
    assert "host: not sampled" in p.stdout


def test_doctor_json_is_the_same_report() -> None:
    p = _doctor("--sample", "0.1", "--priority", "30", "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["rt_priority"] == 30
    assert r["processes"]["sensor"]["asks_priority"] == 25
    assert set(r["processes"]) == {"plant", "sensor", "controller", "bus", "recorder"}
    assert r["sample"]["wall_s"] > 0 and 0 <= r["sample"]["steal_share"] <= 1
    assert r["verdict"].startswith("realtime: ")
    assert {"name", "uid"} <= set(r["user"])


def test_doctor_help_says_what_it_does() -> None:
    p = subprocess.run([str(FORCERIG), "doctor", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0
    assert "realtime-setup USER" in p.stdout and "--sample SECONDS" in p.stdout


@pytest.mark.skipif(not Path("/usr/bin/python3").exists(), reason="no system python3")
def test_the_module_runs_on_the_system_python_without_the_venv() -> None:
    """What ./dev realtime-setup relies on: the file runs alone, stdlib only."""
    p = subprocess.run(["/usr/bin/python3", "-I", str(ROOT / "rig/launch/machine.py"),
                        "doctor", "--sample", "0"], capture_output=True, text=True,
                       timeout=60, cwd="/")
    assert p.returncode == 0, p.stderr
    assert "plant:" in p.stdout and "realtime: " in p.stdout


# -- realtime-setup, into a temporary root ----------------------------------------------

@pytest.fixture
def fake_root(tmp_path: Path) -> Path:
    """A root with what realtime_setup reads: users alice and bob, a few groups (gid 999
    taken), a gshadow readable by root and group shadow only."""
    etc = tmp_path / "etc"
    etc.mkdir()
    (etc / "passwd").write_text("root:x:0:0:root:/root:/bin/bash\n"
                                "alice:x:1000:1000::/home/alice:/bin/bash\n"
                                "bob:x:1001:1001::/home/bob:/bin/bash\n")
    (etc / "group").write_text("root:x:0:\nusers:x:100:\nsystemd-journal:x:999:\n"
                               "alice:x:1000:\nbob:x:1001:\n")
    (etc / "gshadow").write_text("root:*::\nusers:*::\nsystemd-journal:!::\nalice:!::\n"
                                 "bob:!::\n")
    (etc / "gshadow").chmod(0o640)
    return tmp_path


def test_realtime_setup_makes_the_group_adds_the_user_writes_the_limit(fake_root: Path) -> None:
    said = machine.realtime_setup(fake_root, "alice")
    etc = fake_root / "etc"
    assert "realtime:x:998:alice\n" in (etc / "group").read_text()
    assert (etc / "group").read_text().startswith("root:x:0:\nusers:x:100:\n")
    assert (etc / "gshadow").read_text().endswith("bob:!::\nrealtime:!::alice\n")
    assert (etc / "gshadow").stat().st_mode & 0o777 == 0o640  # its mode kept
    assert (etc / "group-").read_text() == (  # the old file kept, as the shadow tools do
        "root:x:0:\nusers:x:100:\nsystemd-journal:x:999:\nalice:x:1000:\nbob:x:1001:\n")
    limits = fake_root / machine.LIMITS_FILE
    text = limits.read_text()
    assert "@realtime - rtprio 95\n" in text and "./dev realtime-setup" in text
    assert all(x.startswith(("#", "@")) for x in text.splitlines())
    assert not list(etc.glob("*.lock")) and not list(etc.glob("*+"))
    assert said[0] == "group realtime: made (gid 998), with alice in it"
    assert any("log in again" in x and "ulimit -r` shows 95" in x for x in said)
    assert any("pam_limits.so" in x for x in said)  # this root has no etc/pam.d


def test_realtime_setup_is_idempotent_and_adds_another_user(fake_root: Path) -> None:
    machine.realtime_setup(fake_root, "alice")
    files = {p: p.read_text() for p in (fake_root / "etc").rglob("*") if p.is_file()}
    said = machine.realtime_setup(fake_root, "alice")
    assert {p: p.read_text() for p in files} == files
    assert "alice in it already" in said[0] and "there already" in said[1]
    machine.realtime_setup(fake_root, "bob")
    assert "realtime:x:998:alice,bob\n" in (fake_root / "etc/group").read_text()
    assert "realtime:!::alice,bob\n" in (fake_root / "etc/gshadow").read_text()


def test_realtime_setup_joins_an_existing_group_and_fills_gshadow(fake_root: Path) -> None:
    group = fake_root / "etc/group"
    group.write_text(group.read_text() + "realtime:x:500:bob")  # no final newline
    (fake_root / "etc/pam.d").mkdir()
    (fake_root / "etc/pam.d/login").write_text("session    required   pam_limits.so\n")
    said = machine.realtime_setup(fake_root, "alice")
    assert group.read_text().endswith("bob:x:1001:\nrealtime:x:500:bob,alice\n")
    assert "realtime:!::alice\n" in (fake_root / "etc/gshadow").read_text()
    assert said[0] == "group realtime: there already (gid 500); alice added to it"
    assert not any("pam_limits" in x for x in said)


def test_realtime_setup_refuses_a_missing_user_and_touches_nothing(fake_root: Path) -> None:
    before = (fake_root / "etc/group").read_text()
    with pytest.raises(RealtimeSetupError, match="no user 'mallory' on this machine"):
        machine.realtime_setup(fake_root, "mallory")
    with pytest.raises(RealtimeSetupError, match="not a user name"):
        machine.realtime_setup(fake_root, "alice:x")
    assert (fake_root / "etc/group").read_text() == before
    assert not (fake_root / machine.LIMITS_FILE).exists()


def test_realtime_setup_waits_for_no_one_holding_the_lock(fake_root: Path) -> None:
    (fake_root / "etc/group.lock").write_text("12345")
    with pytest.raises(RealtimeSetupError, match=r"group\.lock exists"):
        machine.realtime_setup(fake_root, "alice")
    assert "realtime" not in (fake_root / "etc/group").read_text()
    assert not (fake_root / "etc/gshadow.lock").exists()


def test_the_file_entry_takes_sudo_user_and_refuses_without_a_user(
        fake_root: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("SUDO_USER", raising=False)
    assert machine.main(["realtime-setup", "--root", str(fake_root)]) == 1
    assert "whose account? sudo ./dev realtime-setup USER" in capsys.readouterr().err
    monkeypatch.setenv("SUDO_USER", "bob")
    assert machine.main(["realtime-setup", "--root", str(fake_root)]) == 0
    out = capsys.readouterr().out
    assert "[realtime-setup] group realtime: made (gid 998), with bob in it" in out
    assert machine.main(["realtime-setup", "mallory", "--root", str(fake_root)]) == 1
    assert "realtime-setup: error: no user 'mallory'" in capsys.readouterr().err


def test_dev_realtime_setup_not_as_root_names_the_command(tmp_path: Path) -> None:
    """Against the real /, as a user who cannot write it (nobody, when the tests run as
    root): refused before anything is read, exit 1, the command to run named."""
    if shutil.which("bash") is None:
        pytest.skip("no bash")
    demote = 65534 if os.geteuid() == 0 else None
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(tmp_path)}
    p = subprocess.run(["bash", str(ROOT / "dev"), "realtime-setup", "alice"],
                       capture_output=True, text=True, timeout=60, env=env, user=demote,
                       cwd=tmp_path)
    if p.returncode != 1 and "Permission denied" in p.stderr:
        pytest.skip(f"the repository is not readable by uid {demote}")
    assert p.returncode == 1, p.stdout + p.stderr
    assert "run it as root: sudo ./dev realtime-setup alice" in p.stderr
    assert p.stdout == ""


# -- the kernel, as a 1 kHz loop sees it -----------------------------------------------------
def _kernel_files(tmp_path: Path, cmdline: str = "", debugfs: str | None = None,
                  idle: str = "haltpoll", poll: str = "0") -> tuple[Path, Path]:
    proc, sysfs = tmp_path / "proc", tmp_path / "sys"
    proc.mkdir(parents=True)
    (proc / "cmdline").write_text(cmdline)
    (proc / "stat").write_text("cpu  100 0 50 800 0 0 0 50 0 0\n")
    (sysfs / "devices/system/cpu/cpuidle").mkdir(parents=True)
    (sysfs / "devices/system/cpu/cpuidle/current_driver").write_text(idle + "\n")
    (sysfs / "module/haltpoll/parameters").mkdir(parents=True)
    (sysfs / "module/haltpoll/parameters/guest_halt_poll_ns").write_text(poll + "\n")
    if debugfs is not None:
        (sysfs / "kernel/debug/sched").mkdir(parents=True)
        (sysfs / "kernel/debug/sched/preempt").write_text(debugfs)
    return proc, sysfs


def test_the_preemption_model_is_read_from_debugfs_then_the_cmdline_then_the_build(
        tmp_path: Path) -> None:
    from forcerig.rig.launch.machine import kernel_timing

    proc, sysfs = _kernel_files(tmp_path / "a", "quiet preempt=none nomodule",
                                "none voluntary (full) lazy\n")
    k = kernel_timing(proc, sysfs, "#1 SMP PREEMPT_DYNAMIC")
    assert (k.preempt, k.preempt_from) == ("full", "/sys/kernel/debug/sched/preempt")
    proc, sysfs = _kernel_files(tmp_path / "b", "quiet preempt=none nomodule")
    k = kernel_timing(proc, sysfs, "#1 SMP PREEMPT_DYNAMIC")
    assert (k.preempt, k.preempt_from) == ("none", "preempt= on /proc/cmdline")
    assert k.lines()[0] == ("preempt=none (preempt= on /proc/cmdline): a realtime wake-up "
                            "waits for the running task to reach a scheduling point, so some "
                            "steps will be late")
    proc, sysfs = _kernel_files(tmp_path / "c")
    assert kernel_timing(proc, sysfs, "#1 SMP PREEMPT_RT").preempt == "rt"
    assert kernel_timing(proc, sysfs, "#1 SMP PREEMPT_DYNAMIC").preempt == "dynamic"


def test_the_idle_driver_and_the_steal_are_said_with_what_they_mean(tmp_path: Path) -> None:
    from forcerig.rig.launch.machine import kernel_timing

    proc, sysfs = _kernel_files(tmp_path, "preempt=full")
    k = kernel_timing(proc, sysfs)
    assert (k.cpuidle, k.halt_poll_ns) == ("haltpoll", 0)
    assert k.steal_share == pytest.approx(50 / 1000)
    preempt, idle, steal = k.lines()
    assert "preempts the running task at once" in preempt
    assert idle.startswith("cpuidle haltpoll: an idle vCPU halts at once")
    assert steal.startswith("host steal 5.00% of CPU time since boot") and "over the 1%" in steal
