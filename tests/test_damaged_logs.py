"""``forcerig analyse`` on any file, and ``forcerig recover``: a clear error for what is
not a log, what can be read of one that is unfinished or cut, and a finished copy."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from forcerig.rig.metrics.analysis import read_log

pytestmark = pytest.mark.slow


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forcerig.rig.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("logs")
    r = _cli("run", "III-1", "--set", "run.duration=1", "--out", "good.mcap", "--no-progress",
             cwd=d)
    assert (d / "good.mcap").is_file(), r.stdout + r.stderr
    return d / "good.mcap"


def test_what_is_not_a_log_is_refused_by_name(good: Path, tmp_path: Path) -> None:
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "random.mcap").write_bytes(os.urandom(5000))
    (tmp_path / "twenty.mcap").write_bytes(good.read_bytes()[:20])
    for name, words in [("empty.mcap", "an empty file"), ("random.mcap", "not an MCAP log"),
                        ("twenty.mcap", "no run's scenario"), ("none.mcap", "no such log")]:
        r = _cli("analyse", name, "--no-plot", cwd=tmp_path)
        assert r.returncode == 2 and words in r.stderr and name in r.stderr, r.stderr
        assert "Traceback" not in r.stdout + r.stderr


@pytest.mark.parametrize("cut", ["half", "last_100_bytes"])
def test_a_cut_log_is_analysed_as_far_as_it_goes_and_recovered(
        good: Path, tmp_path: Path, cut: str) -> None:
    data = good.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2] if cut == "half"
                                        else data[:-100])
    whole = read_log(good)
    part = read_log(tmp_path / "cut.mcap")
    assert part.damage and 0 < part.read <= whole.read
    assert part.get("plant/state") == whole.get("plant/state")[: len(part.get("plant/state"))]
    r = _cli("analyse", "cut.mcap", "--no-plot", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "DAMAGED LOG" in r.stdout and f"recovered {part.read} messages" in r.stdout
    r = _cli("recover", "cut.mcap", cwd=tmp_path)
    assert r.returncode == 0 and f"wrote {part.read} messages" in r.stdout, r.stderr
    fixed = tmp_path / "cut.recovered.mcap"
    with fixed.open("rb") as f:  # finished: it has a summary an indexed reader uses
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == part.read
    again = read_log(fixed)
    assert not again.damage and again.topics == part.topics and again.metadata == part.metadata


def test_the_log_of_a_killed_orchestrator_is_recovered(tmp_path: Path, no_leftovers: None,
                                                       forcerig_run) -> None:
    rig = forcerig_run(["III-1", "--set", "run.duration=60", "--out", "killed.mcap",
                        "--no-progress"], cwd=tmp_path)
    rig.wait_ready()
    time.sleep(2.0)
    rig.p.send_signal(signal.SIGKILL)
    rig.p.wait()
    log = read_log(tmp_path / "killed.mcap")
    assert log.damage and len(log.get("plant/state")) > 0
    r = _cli("recover", "killed.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert read_log(tmp_path / "killed.recovered.mcap").read == log.read
