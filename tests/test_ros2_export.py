"""``forcerig export ros2``: a run's log as a rosbag2 that ROS 2 tools play, read back with
rosbags' own reader -- every message, its type, count, value and stamp against the
forcerig log -- and bad input refused with exit 2 and nothing written."""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from forcerig.bus.wire import schema
from forcerig.rig import cli, scenario
from forcerig.rig.launch.orchestrator import Orchestrator
from forcerig.rig.metrics.analysis import read_log
from forcerig.rig.recording import ros2bag
from forcerig.rig.recording.viz import joint_transforms, parse_urdf, quaternion

TYPES = {
    "/joint_states": "sensor_msgs/msg/JointState", "/tf": "tf2_msgs/msg/TFMessage",
    "/robot_description": "std_msgs/msg/String",
    "/ft_sensor/wrench": "geometry_msgs/msg/WrenchStamped",
    "/ft_sensor/wrench_true": "geometry_msgs/msg/WrenchStamped",
    "/can/rx": "can_msgs/msg/Frame", "/controller/command": "std_msgs/msg/Float64MultiArray",
    "/controller/f_des": "std_msgs/msg/Float64", "/plant/loop_delay": "std_msgs/msg/Int32"}


@pytest.fixture(scope="module")
def run_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short V-1 run (contact, the force law, CAN), in lockstep."""
    out = tmp_path_factory.mktemp("ros2") / "V-1.mcap"
    res = Orchestrator(scenario.load("V-1", {"run.duration": 0.3}), out, progress=False).run()
    assert res.ok, res.failure
    return out


def _bag(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of a bag by topic: (bag time, the deserialized message)."""
    from rosbags.rosbag2 import Reader

    ts = ros2bag._typestore()
    got: dict[str, list[tuple[int, Any]]] = {}
    with Reader(path) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        assert types == TYPES
        for c, t, raw in r.messages():
            got.setdefault(c.topic, []).append((t, ts.deserialize_cdr(raw, c.msgtype)))
        qos = {c.topic: c.ext.offered_qos_profiles for c in r.connections}
    for latched in ("/robot_description", "/controller/f_des"):  # as ros2 bag records one
        assert [q.durability.name for q in qos[latched]] == ["TRANSIENT_LOCAL"]
    return got


def _stamp(h: Any) -> int:
    return h.stamp.sec * 10**9 + h.stamp.nanosec


def test_the_bag_holds_every_message_of_the_log_as_ros2_types(
        run_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "V-1.ros2"
    assert cli.main(["export", "ros2", str(run_log), "-o", str(out), "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["V-1.ros2.mcap", "metadata.yaml"]
    with (out / "V-1.ros2.mcap").open("rb") as f:
        assert make_reader(f).get_header().profile == "ros2"
    bag = _bag(out)
    log = read_log(run_log)
    pre = log.prefix

    def msgs(topic: str) -> list[tuple[int, Any]]:
        return list(zip(log.log_ns[topic], log.topics[topic], strict=True))

    # the states: joint states, transforms, loop delays, at the log's own times
    states = msgs(f"{pre}/{schema.STATE}")
    assert len(bag["/joint_states"]) == len(bag["/tf"]) == len(states) > 200
    with run_log.open("rb") as f:
        urdf = next(a.data.decode() for a in make_reader(f).iter_attachments()
                    if a.name == "puma560.urdf")
    joints = parse_urdf(urdf)[0]
    for (t, js), (_, tf), (ns, st) in zip(bag["/joint_states"], bag["/tf"], states,
                                          strict=True):
        assert t == ns == _stamp(js.header)
        assert js.name == [j.name for j in joints if j.revolute]
        assert js.position.tolist() == st["q"] and js.velocity.tolist() == st["dq"]
        assert js.effort.tolist() == st["tau"]
        want = joint_transforms(joints, st["q"])
        assert [(x.header.frame_id, x.child_frame_id) for x in tf.transforms] == [
            (p, c) for p, c, _ in want]
        for x, (_, _, M) in zip(tf.transforms, want, strict=True):
            tr, rot = x.transform.translation, x.transform.rotation
            assert [tr.x, tr.y, tr.z] == M[:3, 3].tolist()
            assert (rot.x, rot.y, rot.z, rot.w) == quaternion(M[:3, :3])
    delays = [(ns, st["step"] - 1 - st["cmd_step"]) for ns, st in states if st["cmd_step"] >= 0]
    assert [(t, m.data) for t, m in bag["/plant/loop_delay"]] == delays
    # the wrenches: as measured (the samples) and true (the truths), [Tx..Fz] -> torque, force
    for topic, src in (("/ft_sensor/wrench", schema.SAMPLE),
                       ("/ft_sensor/wrench_true", schema.TRUTH)):
        want_w = msgs(f"{pre}/{src}")
        assert len(bag[topic]) == len(want_w) > 200
        for (t, w), (ns, m) in zip(bag[topic], want_w, strict=True):
            assert t == ns == _stamp(w.header) and w.header.frame_id == "ft_sensor"
            v = w.wrench
            assert [v.torque.x, v.torque.y, v.torque.z, v.force.x, v.force.y, v.force.z] == \
                m["wrench_S"]
    # the commands' torques, and every CAN frame as ros2_socketcan publishes it
    cmds = msgs(f"{pre}/{schema.COMMAND}")
    assert [(t, m.data.tolist()) for t, m in bag["/controller/command"]] == [
        (ns, c["tau"]) for ns, c in cmds]
    can = next(t for t in log.topics if t.startswith("can/"))
    frames = msgs(can)
    assert len(bag["/can/rx"]) == len(frames) == 2 * len(bag["/ft_sensor/wrench"])
    for (t, fr), (ns, f) in zip(bag["/can/rx"], frames, strict=True):
        assert t == ns == _stamp(fr.header) and fr.header.frame_id == f["channel"]
        assert (fr.id, fr.is_extended, fr.dlc) == (f["arbitration_id"], f["is_extended_id"],
                                                  f["dlc"])
        assert fr.data.tolist()[:f["dlc"]] == f["data"] and not fr.is_rtr and not fr.is_error
    # the latched ones, once, at the bag's start
    first = min(t for v in bag.values() for t, _ in v)
    assert [(t, m.data) for t, m in bag["/robot_description"]] == [(first, urdf)]
    f_des = log.scenario.controller.f_des
    assert [(t, m.data) for t, m in bag["/controller/f_des"]] == [(first, f_des)]
    assert not math.isnan(f_des)


def test_the_default_bag_is_beside_the_log_and_progress_is_said(
        run_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "run.mcap"
    shutil.copy(run_log, log)
    monkeypatch.setattr(ros2bag, "PROGRESS_EVERY", 1000)
    assert cli.main(["export", "ros2", str(log)]) == 0
    out, err = capsys.readouterr()
    assert (tmp_path / "run.ros2" / "metadata.yaml").is_file()
    assert "[export] 1000 of " in err and f"ros2 bag play {tmp_path / 'run.ros2'}" in out


def test_bad_input_exits_2_and_writes_nothing(
        run_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "text.mcap").write_text("not a log\n")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(run_log.read_bytes()[: run_log.stat().st_size // 2])
    taken = tmp_path / "taken"
    taken.mkdir()
    cases = {
        "text.mcap": (["export", "ros2", str(tmp_path / "text.mcap")], "not an MCAP log"),
        "cut.mcap": (["export", "ros2", str(cut)], "not a finished log"),
        "nope.mcap": (["export", "ros2", str(tmp_path / "nope.mcap")], "no such log"),
        "taken": (["export", "ros2", str(run_log), "-o", str(taken)], "exists already"),
    }
    before = sorted(p.name for p in tmp_path.iterdir())
    for name, (argv, says) in cases.items():
        assert cli.main(argv) == 2, name
        err = capsys.readouterr().err
        assert name in err and says in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no bag, no leftovers
    assert not any(taken.iterdir())
    with pytest.raises(SystemExit):  # a format it does not know: argparse's own refusal
        cli.main(["export", "ros1", str(run_log)])
    assert "invalid choice: 'ros1'" in capsys.readouterr().err
    assert np.isfinite(run_log.stat().st_size)


def test_a_panda_log_carries_its_urdf_and_exports_its_joint_names(tmp_path: Path) -> None:
    # any arm: the log attaches the URDF the rig ran, the view and the bag draw that one
    from forcerig.rig.launch.inproc import InprocRun

    out = tmp_path / "panda.mcap"
    res = InprocRun(scenario.load("panda/III-1", {"run.duration": 0.2}), out,
                    progress=False).run()
    assert res.ok, res.failure
    with out.open("rb") as f:
        attached = {a.name: a.data.decode() for a in make_reader(f).iter_attachments()}
    assert "panda.urdf" in attached and "puma560.urdf" not in attached
    joints, visuals = parse_urdf(attached["panda.urdf"])
    assert [j.name for j in joints if j.revolute] == [f"panda_joint{i}" for i in range(1, 8)]
    assert visuals  # the sticks of its links, and the tool
    bag = tmp_path / "bag"
    assert cli.main(["export", "ros2", str(out), "--out", str(bag)]) == 0
    states = _bag(bag)["/joint_states"]
    assert states and states[0][1].name == [f"panda_joint{i}" for i in range(1, 8)]
    assert len(states[0][1].position) == 7
