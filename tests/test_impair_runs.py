"""Impaired links in real runs: reproducible under lockstep, additive in realtime, counted,
and the issue's demo and sweep (lockstep versions) giving the paper's verdicts."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forcerig.rig import scenario
from forcerig.rig.judging.verdict import analyse_log
from forcerig.rig.launch.orchestrator import Orchestrator
from forcerig.rig.metrics.analysis import loop_delay, read_log

pytestmark = pytest.mark.slow

BAD_NETWORK = {
    "run.duration": 0.5,
    "link.command.delay": 1e-3, "link.command.jitter": 1.5e-3, "link.command.jitter_dist": "normal",
    "link.state.loss": 0.05, "link.state.reorder": 0.05, "link.state.reorder_gap": 3e-3,
    "link.can.ge_p": 0.02, "link.can.ge_r": 0.3, "link.can.duplicate": 0.05,
    "link.truth.delay": 1e-3, "link.truth.duplicate": 0.05,
}


def _values(path: Path) -> tuple[list, ...]:
    log = read_log(path)
    return ([m["q"] for m in log.get("plant/state")],
            [m["tau"] for m in log.get("controller/command")],
            [m["counts"] for m in log.get("sensor/sample")],
            [m["cmd_step"] for m in log.get("plant/state")])


def test_impaired_lockstep_runs_replay_exactly_and_follow_the_seed(
        tmp_path: Path, no_leftovers: None) -> None:
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        s = scenario.load("sweep-direct", {**BAD_NETWORK, "run.seed": seed})
        res = Orchestrator(s, tmp_path / f"{name}.mcap", progress=False).run()
        assert res.ok, res.failure
        runs[name] = _values(tmp_path / f"{name}.mcap")
    assert runs["a"] == runs["b"]  # the same network, message for message
    assert runs["a"][3] != runs["c"][3]  # another seed: another network

    # what the log's metadata says is enough to replay it exactly
    r = _forcerig(["replay", str(tmp_path / "a.mcap"), "--out", str(tmp_path / "r.mcap"),
                   "--no-progress"], tmp_path)
    assert r.returncode == 0 and "identical" in r.stdout, r.stdout + r.stderr
    assert _values(tmp_path / "r.mcap") == runs["a"]

    log = read_log(tmp_path / "a.mcap")
    meta = log.metadata["impairments"]
    assert meta["seed"] == "3"
    assert json.loads(meta["command"])["jitter_dist"] == "normal"
    res = analyse_log(log)
    links, recv = res.links.links, res.links.receivers
    assert links["state"]["lost"] > 0 and links["state"]["out_of_order"] > 0
    assert links["can"]["lost"] > 0  # a duplicated frame is the assembler's business (below)
    assert links["truth"]["duplicates"] > 0
    assert recv["plant"]["command_reused"] > 0 and recv["controller"]["state_reused"] > 0
    decoder = res.can_check.decoder  # what the log's own frames say: all sent
    assert decoder["lost"] == 0
    stats = {m["node"]: m["counters"] for m in log.get("stats")}
    # half-pairs (a frame lost or duplicated) are counted by the frame assembler
    assert stats["controller"]["can_unpaired"] > 0


def test_an_injected_command_delay_adds_whole_steps_to_the_loop(
        tmp_path: Path, no_leftovers: None) -> None:
    s = scenario.load("sweep-direct", {"run.duration": 0.3, "link.command.delay": 3e-3})
    assert Orchestrator(s, tmp_path / "d.mcap", progress=False).run().ok
    ld = loop_delay(read_log(tmp_path / "d.mcap"), 1)
    # 1 structural + 3 injected; the first command (the handshake) is not delayed
    assert max(ld.histogram, key=lambda k: ld.histogram[k]) == "4"
    assert ld.max == 4


@pytest.mark.quiet
def test_realtime_impairment_acts_on_top_of_the_transport(
        tmp_path: Path, no_leftovers: None) -> None:
    s = scenario.load("sweep-direct", {"run.duration": 1.0, "run.clock": "realtime",
                                       "link.command.delay": 4e-3})
    assert Orchestrator(s, tmp_path / "rt.mcap", progress=False).run().ok
    log = read_log(tmp_path / "rt.mcap")
    states = log.get("plant/state")
    sent_at = {m["step"]: m["send_ns"] for m in states}
    applied = [m for m in states if m["cmd_step"] >= 0 and m["cmd_step"] in sent_at]
    # a delay can only add: every applied command arrived at least 4 ms after the state it
    # answers was sent. How many commands arrive in time to be applied is the machine's
    # speed (one busy core here: 492 of 1000); a hundred are enough to see the delay
    assert len(applied) > 100
    assert min(m["cmd_recv_ns"] - sent_at[m["cmd_step"]] for m in applied) >= 4_000_000
    # in steps: 4 ms + 1 sample for most commands. A tick that runs late may find a command
    # that came after its deadline; and a stall of over 2 periods slips the plant's clock
    # (bus.timing.clock) rather than catch up, so fewer steps than milliseconds pass for the
    # commands in flight then. Without a slip, 95% of commands are the full 5 steps old
    d = np.asarray([m["step"] - 1 - m["cmd_step"] for m in applied])
    assert np.median(d) >= 5
    plant = next(m["counters"] for m in log.get("stats") if m["node"] == "plant")
    if plant["clock_slips"] == 0:
        assert np.percentile(d, 5) >= 5
    a = analyse_log(log)
    lat = a.latency["controller->plant (command)"]
    assert lat.p50_us is not None and lat.p50_us > 4000
    # the delay is in the hop's flight (a copy arrives when it is due); the wait for the
    # plant's step is apart, and no command is applied before it arrived
    assert all(m["cmd_used_ns"] >= m["cmd_recv_ns"] for m in applied)
    assert a.waiting["controller->plant (command)"].n > 100


@pytest.mark.quiet
def test_a_realtime_state_delay_is_held_at_the_plants_egress(
        tmp_path: Path, no_leftovers: None) -> None:
    """The state link is impaired where it is sent: a state reaches the controller no
    sooner than 3 ms after the plant sent it, the plant says how late it sent the held
    copies, and the controller (which no longer delays it) stamps no arrival of its own.
    How late is this machine's figure (bench/egress.py), not asserted here."""
    s = scenario.load("sweep-direct", {"run.duration": 1.0, "run.clock": "realtime",
                                       "link.state.delay": 3e-3})
    assert Orchestrator(s, tmp_path / "rt.mcap", progress=False).run().ok
    log = read_log(tmp_path / "rt.mcap")
    cmds = log.get("controller/command")
    sent_at = {m["seq"]: m["send_ns"] for m in log.get("plant/state")}
    answered = [m for m in cmds if m["state_seq"] in sent_at and m["state_recv_ns"]]
    assert len(answered) > 100
    assert min(m["state_recv_ns"] - sent_at[m["state_seq"]] for m in answered) >= 3_000_000
    plant = next(m for m in log.get("stats") if m["node"] == "plant")
    assert {"state_release_late_p50_us", "state_release_late_p99_us"} <= set(plant["values"])
    assert plant["values"]["state_release_late_p50_us"] >= 0
    applied = [m for m in log.get("plant/state") if m["cmd_step"] >= 0]
    assert np.median([m["step"] - 1 - m["cmd_step"] for m in applied]) >= 4


def _forcerig(args: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forcerig.rig.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def test_lockstep_demo_with_one_injected_sample_gives_the_papers_verdicts(
        tmp_path: Path, no_leftovers: None) -> None:
    out = tmp_path / "demo"
    r = _forcerig(["demo", "--clock", "lockstep", "--link", "command.delay=1ms", "--set",
                   "run.duration=2.0", "--out", str(out), "--no-progress", "--json"], tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(r.stdout)
    rows = {row["variant"]: row for row in res["rows"]}
    assert rows["direct_kf_0.5"]["measured"] == "converged"
    assert rows["direct_kf_1.5"]["measured"] == "diverging"
    assert rows["integral_kf_20"]["measured"] == "converged"
    assert abs(rows["integral_kf_20"]["mean_force"] - 10.0) < 0.5
    for row in rows.values():
        assert row["delay_p50"] == 2 and row["ok"]  # 1 structural + 1 injected
        assert (row["sampled"] == "converged") == (row["paper"] == "converged")
    assert Path(res["plot"]).stat().st_size > 10_000


def test_sweep_writes_a_map_and_a_csv_and_scores_the_theory(
        tmp_path: Path, no_leftovers: None) -> None:
    out = tmp_path / "sw"
    r = _forcerig(["sweep", "sweep-direct", "--vary", "controller.k_f=0.5,1.5", "--vary",
                   "link.command.delay=0,2ms", "--set", "run.duration=1.6", "--out", str(out),
                   "--no-progress"], tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "right at 4 of 4 points" in r.stdout
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert len(rows) == 4
    for row in rows:
        stable = row["stable"] == "True"
        assert stable == (float(row["controller.k_f"]) < 1)
        assert row["predicted_sampled_stable"] == row["stable"]
        assert int(row["loop_delay_samples"]) == 1 + round(float(row["link.command.delay"])
                                                         * 1000)
    assert (out / "map.png").stat().st_size > 10_000
    again = _forcerig(["sweep", "--replot", str(out)], tmp_path)
    assert again.returncode == 0 and "right at 4 of 4" in again.stdout


def test_inproc_points_go_in_chunks_a_child_and_the_rig_s_one_a_child() -> None:
    from forcerig.rig.experiments.sweep import CHUNK_MAX, chunked

    names = [f"p{i}" for i in range(48)]
    chunks = chunked(names, 2, "inproc")
    assert [n for c in chunks for n in c] == names  # every point once, in order
    assert len(chunks) == 8 and all(len(c) == 6 for c in chunks)  # four a worker
    assert max(len(c) for c in chunked([f"p{i}" for i in range(500)], 2, "inproc")) == CHUNK_MAX
    assert chunked(names[:3], 2, "inproc") == [["p0"], ["p1"], ["p2"]]
    assert chunked(names, 2, "zenoh") == [[n] for n in names]
    assert chunked([], 2, "inproc") == []
