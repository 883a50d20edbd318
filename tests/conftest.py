"""Shared fixtures: run real experiments into a temporary folder, check nothing is left."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import sysconfig
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest


def _become_subreaper() -> None:
    """Orphans of the rigs this session starts come back to it, not to init, so that
    ``no_leftovers`` finds them among its own descendants."""
    from forcerig.rig.launch.forks import become_subreaper

    try:
        become_subreaper()
    except (OSError, AttributeError):
        pass


_become_subreaper()


def _take_ctrl_c_as_a_terminal_does() -> None:
    """Undo an ignored SIGINT, so that the children the tests start get Ctrl-C as a user's
    terminal gives it to them.

    A command started with ``&`` by a shell without job control (``bash -c '... &'``, a
    CI script's background step) has SIGINT ignored, and its children inherit that: a
    Python child then never gets KeyboardInterrupt. ``python -m can.logger``, which a test
    stops with SIGINT as a user stops it with Ctrl-C, then ran on until the test's 15 s
    were out. A handled signal is reset to its default in a child's ``exec``, so handling
    it here gives every child the default.
    """
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


_take_ctrl_c_as_a_terminal_does()


def descendants(root: int | None = None) -> dict[int, str]:
    """Live (not zombie) descendants of ``root`` (this process): PID -> command line.

    Only this test session's own processes: another rig running on the same machine is
    never looked at, let alone stopped.
    """
    root = os.getpid() if root is None else root
    kids: dict[int, list[int]] = {}
    state: dict[int, str] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            rest = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        state[int(d)] = rest[0]
        kids.setdefault(int(rest[1]), []).append(int(d))
    out: dict[int, str] = {}
    todo = list(kids.get(root, []))
    while todo:
        pid = todo.pop()
        todo += kids.get(pid, [])
        if state.get(pid) == "Z":
            continue
        try:
            out[pid] = open(f"/proc/{pid}/cmdline").read().replace("\0", " ").strip()
        except OSError:
            pass
    return out


@pytest.fixture
def no_leftovers():
    """Fail the test if a process it started outlives it (and kill those, by PID)."""
    from forcerig.rig.launch import forks

    before = set(descendants())
    yield
    deadline = time.monotonic() + 5

    def new() -> dict[int, str]:
        # this process's fork servers outlive a run by design (rig.launch.forks)
        keep = before | set(forks.server_pids())
        return {p: c for p, c in descendants().items() if p not in keep}

    left = new()
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = new()
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"processes left running: {left}"


def _venv_borrowing_deps(venv: Path, *, editable: bool) -> Path:
    """A fresh venv at ``venv`` that borrows the test environment's dependencies (DART,
    Zenoh, numpy...) through a ``.pth`` line, with their own ``.pth`` import hooks
    (Pinocchio's cmeel prefix is one); the editable install's hook too only if
    ``editable`` (else the project must come from what is installed into the venv).
    Nothing is downloaded; returns the venv's python."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    python = venv / "bin" / "python"
    site = Path(subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True).stdout.strip())
    deps = Path(sysconfig.get_paths()["purelib"])
    hooks = [ln for pth in sorted(deps.glob("*.pth"))
             if editable or not pth.name.startswith("__editable__")
             for ln in pth.read_text().splitlines() if ln.startswith("import ")]
    (site / "_forcerig_test_deps.pth").write_text("\n".join([str(deps), *hooks]) + "\n")
    return python


@pytest.fixture(scope="session")
def venv_borrowing_deps() -> Callable[..., Path]:
    """:func:`_venv_borrowing_deps`: ``make(venv_dir, editable=...) -> its python``."""
    return _venv_borrowing_deps


@pytest.fixture
def out(tmp_path: Path) -> Path:
    """Where a test's MCAP log goes."""
    return tmp_path / "run.mcap"


@pytest.fixture
def family() -> Callable[[int | None], dict[int, str]]:
    """:func:`descendants`, for a test that follows the processes it started by PID."""
    return descendants


class RigCommand:
    """A ``forcerig run ...`` a test started in the background, and the node it was told
    to start by hand (``--external``); everything here is stopped by PID."""

    def __init__(self, args: list[str], cwd: Path | None) -> None:
        self.p = subprocess.Popen([sys.executable, "-m", "forcerig.rig.cli", "run", *args],
                                  cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
        self.node: subprocess.Popen[str] | None = None

    def wait_ready(self, node_args: list[str] | None = None,
                   node_cmd: Callable[[str, str, str], list[str]] | None = None) -> None:
        """Read the run's stderr until its nodes are ready; if it asks for an external
        node, start it: ``forcerig node NAME --connect .. --can .. *node_args``, or the
        command ``node_cmd(NAME, ENDPOINT, CAN_SPEC)`` gives."""
        assert self.p.stderr is not None
        for line in self.p.stderr:
            m = re.search(r"external node\(s\) (\w+).*--connect (\S+) --can (\S+)", line)
            if m and (node_args is not None or node_cmd is not None):
                cmd = (node_cmd(m[1], m[2], m[3]) if node_cmd is not None else
                       [sys.executable, "-m", "forcerig.rig.cli", "node", m[1], "--connect",
                        m[2], "--can", m[3], *(node_args or [])])
                self.node = subprocess.Popen(cmd, stdout=subprocess.PIPE,
                                             stderr=subprocess.STDOUT, text=True)
            if "all nodes ready" in line:
                return
        raise AssertionError(f"the run ended before its nodes were ready (exit {self.p.wait()})")

    def stop(self) -> None:
        for proc in (self.p, self.node):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.fixture
def forcerig_run() -> Iterator[Callable[..., RigCommand]]:
    """Start ``forcerig run ARGS`` (``cwd=`` optional); stopped by PID after the test."""
    started: list[RigCommand] = []

    def start(args: list[str], cwd: Path | None = None) -> RigCommand:
        started.append(RigCommand(args, cwd))
        return started[-1]

    yield start
    for r in started:
        r.stop()
