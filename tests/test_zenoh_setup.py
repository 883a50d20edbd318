"""The rig's Zenoh set-up without its processes: prefixes, endpoints, encodings, the state
files of running rigs, and what ``forcerig echo`` prints of a fake rig's traffic.

The Zenoh tests run a router and the rig's own node runtime (``bus.runtime.node.NodeRuntime``) in
this process, on loopback with scouting off; nothing here starts a process but one that
exits at once (a PID known to be dead).
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from forcerig.bus.runtime.node import NodeRuntime
from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import JointState, PlantTruth, SensorSample, check_prefix
from forcerig.bus.wire.session import (
    JSON,
    LOG_BATCH,
    check_endpoint,
    encoding_for,
    open_session,
    start_router,
)
from forcerig.errors import ConfigError, RigError
from forcerig.rig.cli import main as cli_main
from forcerig.rig.recording import watch


@pytest.mark.parametrize("name", ["forcerig", "rig-a", "rig_b.2", "R1", "a:b", "x=y", "é"])
def test_a_prefix_is_one_key_chunk(name: str) -> None:
    assert check_prefix(name) == name


@pytest.mark.parametrize(("name", "why"), [
    ("", "empty"), ("a/b", "'/'"), ("rig*", "'*'"), ("$*", "'$'"), ("what?", "'?'"),
    ("a#b", "'#'"), ("two words", "' '"), ("tab\there", "'\\t'"), ("@admin", "'@'"),
])
def test_a_prefix_that_is_no_key_chunk_is_refused_naming_flag_and_value(
        name: str, why: str) -> None:
    with pytest.raises(ConfigError) as exc:
        check_prefix(name)
    # below the CLI the setting is named option.prefix; the CLI says --prefix
    assert str(exc.value).startswith(f"option.prefix {name!r}: not a Zenoh key chunk")
    assert why in str(exc.value)


def test_the_command_line_refuses_a_bad_prefix_with_exit_2(capsys: pytest.CaptureFixture
                                                             ) -> None:
    with pytest.raises(SystemExit) as exc:
        cli_main(["run", "III-1", "--prefix", "a/b"])
    assert exc.value.code == 2
    assert "--prefix 'a/b': not a Zenoh key chunk (it holds '/')" in capsys.readouterr().err


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/127.0.0.2:1", "tcp/[::1]:7447",
                                      "tcp/localhost:7447"])
def test_a_loopback_router_needs_no_permission(endpoint: str) -> None:
    assert check_endpoint(endpoint, flag="--router") == endpoint


def test_a_remote_router_is_refused_unless_allowed_naming_flag_and_value(
        capsys: pytest.CaptureFixture) -> None:
    # below the CLI the option is named (option.allow_remote); the CLI says its flag
    with pytest.raises(ConfigError, match=r"^--router tcp/10\.1\.2\.3:7447: not on loopback; "
                       r"pass option\.allow_remote"):
        check_endpoint("tcp/10.1.2.3:7447", flag="--router")
    assert check_endpoint("tcp/10.1.2.3:7447", allow_remote=True) == "tcp/10.1.2.3:7447"
    assert cli_main(["run", "III-1", "--router", "tcp/192.168.7.9:7447"]) == 2
    err = capsys.readouterr().err
    assert "--router tcp/192.168.7.9:7447: not on loopback; pass --allow-remote" in err
    with pytest.raises(ConfigError, match=r"^--router 'tcp/nowhere': not a Zenoh endpoint"):
        check_endpoint("tcp/nowhere", flag="--router")


def test_a_router_of_ones_own_takes_no_port_or_listen(capsys: pytest.CaptureFixture) -> None:
    assert cli_main(["run", "III-1", "--router", "tcp/127.0.0.1:7447", "--listen",
                     "tcp/127.0.0.2:7448"]) == 2
    err = capsys.readouterr().err
    assert "--router tcp/127.0.0.1:7447: the rig spawns no router of its own" in err
    assert "--listen (which are its router's) do not apply" in err and "option." not in err
    with pytest.raises(SystemExit):
        cli_main(["demo", "--listen", "tcp/127.0.0.2:0"])  # a port nobody could be told
    assert "--listen tcp/127.0.0.2:0: give the port" in capsys.readouterr().err


def test_each_topic_has_its_encoding() -> None:
    assert encoding_for("plant/state") == JSON
    assert encoding_for("event/plant") == JSON
    assert encoding_for("control") == JSON
    assert encoding_for("log/plant") == LOG_BATCH
    assert str(LOG_BATCH) == "application/octet-stream;forcerig.LogBatch"
    assert str(JSON) == "application/json"


# -- the state files of running rigs -----------------------------------------------------

def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def _state(directory: Path, name: str, **over: object) -> Path:
    body = {"pid": os.getpid(), "endpoint": "tcp/127.0.0.1:7447", "prefix": "forcerig",
            "scenario": "III-1", "clock": "lockstep", "log": "runs/III-1.mcap",
            "listen": [], "router": "spawned", "started_unix_ns": 1,
            "proc_start": watch._proc_start(os.getpid()), **over}
    path = directory / name
    path.write_text(json.dumps(body))
    return path


def test_the_state_file_is_written_and_removed(tmp_path: Path) -> None:
    live = watch.write_live(directory=tmp_path, endpoint="tcp/127.0.0.1:9", prefix="p",
                            scenario="demo", clock="realtime", log="x.mcap")
    (rig,) = watch.live_rigs(tmp_path)
    assert (rig.pid, rig.endpoint, rig.prefix, rig.scenario) == (os.getpid(), "tcp/127.0.0.1:9",
                                                                 "p", "demo")
    live.remove()
    assert watch.live_rigs(tmp_path) == []
    live.remove()  # twice is no error


def test_stale_state_files_are_ignored_and_removed(tmp_path: Path) -> None:
    dead = _state(tmp_path, "1-0.json", pid=_dead_pid())
    reused = _state(tmp_path, "2-0.json", proc_start="1")  # our PID, another process's start
    _state(tmp_path, "3-0.json", prefix="alive")
    (tmp_path / "4-0.json").write_text("{not json")  # being written: skipped, kept
    assert [r.prefix for r in watch.live_rigs(tmp_path)] == ["alive"]
    assert not dead.exists() and not reused.exists()
    assert (tmp_path / "4-0.json").exists()


def test_a_rig_is_found_by_its_state_file_its_prefix_or_its_port(tmp_path: Path) -> None:
    with pytest.raises(RigError, match="no running rig found"):
        watch.find_rig(directory=tmp_path)
    # no state file needed with a port: the prefix is the default, or --prefix
    assert watch.find_rig(port=7000, directory=tmp_path)[:2] == ("tcp/127.0.0.1:7000",
                                                                 "forcerig")
    _state(tmp_path, "a.json", prefix="rig-a", endpoint="tcp/127.0.0.1:7447",
           listen=["tcp/127.0.0.2:7448"])
    assert watch.find_rig(directory=tmp_path)[:2] == ("tcp/127.0.0.1:7447", "rig-a")
    # by another address of its router: the prefix comes from the file
    assert watch.find_rig(connect="tcp/127.0.0.2:7448", directory=tmp_path)[1] == "rig-a"
    _state(tmp_path, "b.json", prefix="rig-b", endpoint="tcp/127.0.0.1:7447",
           started_unix_ns=2)
    with pytest.raises(RigError, match="several rigs are running") as exc:
        watch.find_rig(directory=tmp_path)
    assert "rig 'rig-a'" in str(exc.value) and "rig 'rig-b'" in str(exc.value)
    with pytest.raises(RigError, match="several rigs share the router"):
        watch.find_rig(port=7447, directory=tmp_path)
    assert watch.find_rig(prefix="rig-b", directory=tmp_path)[1] == "rig-b"
    assert watch.find_rig(port=7447, prefix="rig-b", directory=tmp_path)[2].prefix == "rig-b"
    with pytest.raises(RigError, match=r"matching option\.prefix rig-c"):
        watch.find_rig(prefix="rig-c", directory=tmp_path)
    with pytest.raises(ConfigError, match="not on loopback"):
        watch.find_rig(connect="tcp/10.0.0.1:7447", directory=tmp_path)


# -- a fake rig: the nodes' own runtime, in this process ------------------------------------

PREFIX = "fake-rig"


@pytest.fixture
def router() -> Iterator[str]:
    """A Zenoh router in this process; its loopback endpoint."""
    session, endpoint = start_router()
    yield endpoint
    session.close()


@pytest.fixture
def keep_signals() -> Iterator[None]:
    """A NodeRuntime takes SIGINT and SIGTERM (a node's main thread does): give them back."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in old.items():
        signal.signal(s, h)


def _state_msg(k: int) -> JointState:
    return JointState(step=k, t=k * 1e-3, seq=k, send_ns=time.monotonic_ns(), q=[0.0] * 6,
                      dq=[0.0] * 6, tau=[0.0] * 6, cmd_step=k - 1, cmd_seq=k - 1,
                      cmd_recv_ns=0, mode="run")


def _truth_msg(k: int) -> PlantTruth:
    return PlantTruth(step=k, t=k * 1e-3, seq=k, send_ns=time.monotonic_ns(),
                      wrench_S=[0.0] * 6, tip_W=[0.0] * 3, f_contact_W=[0.0] * 3,
                      f_dist_W=[0.0] * 3, p_dist_W=[0.0] * 3, in_contact=False, env_x=0.0)


def _sample_msg(k: int) -> SensorSample:
    return SensorSample(step=k, seq=k, send_ns=time.monotonic_ns(), sample=k, truth_seq=k,
                        truth_recv_ns=0, counts=[0] * 6, status=0, wrench_S=[0.0] * 6)


@pytest.fixture
def fake_rig(router: str, keep_signals: None) -> Iterator[str]:
    """A plant and a sensor runtime under PREFIX, publishing as the real nodes do (state
    and truth on the wire and in the plant's log batches, sensor samples in the sensor's
    batches only) every 2 ms until the test ends; yields the router's endpoint."""
    plant = NodeRuntime("plant", router, PREFIX)
    sensor = NodeRuntime("sensor", router, PREFIX)
    stop = threading.Event()

    def run() -> None:
        k = 0
        while not stop.wait(0.002):
            plant.publish("plant/state", _state_msg(k))
            plant.publish("plant/truth", _truth_msg(k))
            sensor.publish("sensor/sample", _sample_msg(k), wire=False)
            if k % 50 == 0:
                plant.event("tick", f"step {k}")
            k += 1

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        yield router
    finally:
        stop.set()
        t.join()
        plant.close()
        sensor.close()


def test_every_publication_of_a_node_carries_its_encoding(fake_rig: str) -> None:
    s = open_session(fake_rig, mode="client")
    sub = s.declare_subscriber(f"{PREFIX}/**", zenoh.handlers.FifoChannel(4096))
    try:
        got: dict[str, str] = {}
        deadline = time.monotonic() + 10
        want = {f"{PREFIX}/plant/state", f"{PREFIX}/plant/truth", f"{PREFIX}/log/plant",
                f"{PREFIX}/log/sensor", f"{PREFIX}/event/plant"}
        while not want <= set(got) and time.monotonic() < deadline:
            smp = sub.recv()
            got[str(smp.key_expr)] = str(smp.encoding)
    finally:
        sub.undeclare()
        s.close()
    assert got[f"{PREFIX}/plant/state"] == "application/json"
    assert got[f"{PREFIX}/plant/truth"] == "application/json"
    assert got[f"{PREFIX}/event/plant"] == "application/json"
    assert got[f"{PREFIX}/log/plant"] == "application/octet-stream;forcerig.LogBatch"
    assert got[f"{PREFIX}/log/sensor"] == "application/octet-stream;forcerig.LogBatch"
    assert set(got) <= want  # nothing else is sent: sensor/sample only in the batches


def _echo(endpoint: str, topic: str, count: int, with_key: bool = True) -> list[dict]:
    s = watch.connect_reader(endpoint)
    out, err = io.StringIO(), io.StringIO()
    try:
        why, got = watch.echo(s, PREFIX, topic, count=count, with_key=with_key, out=out,
                              err=err)
    finally:
        s.close()
    assert why == f"{count} messages" and got
    assert err.getvalue() == ""  # every message decoded as its type
    return [json.loads(line) for line in out.getvalue().splitlines()]


def test_echo_prints_a_topic_from_the_wire_once_and_in_order(fake_rig: str) -> None:
    lines = _echo(fake_rig, "plant/state", 20)
    assert {ln["key"] for ln in lines} == {f"{PREFIX}/plant/state"}
    assert all("via" not in ln for ln in lines)  # not the copies in the log batches
    seqs = [ln["msg"]["seq"] for ln in lines]
    assert seqs == list(range(seqs[0], seqs[0] + 20))
    bare = _echo(fake_rig, f"{PREFIX}/plant/state", 2, with_key=False)  # a whole key too
    assert set(bare[0]) == set(JointState.__struct_fields__)


def test_echo_takes_what_travels_only_in_log_batches_from_them(fake_rig: str) -> None:
    lines = _echo(fake_rig, "sensor/sample", 15)  # a batch carries several: 15, not more
    assert len(lines) == 15
    assert {(ln["key"], ln["via"]) for ln in lines} == {
        (f"{PREFIX}/sensor/sample", f"{PREFIX}/log/sensor")}
    seqs = [ln["msg"]["seq"] for ln in lines]
    assert seqs == list(range(seqs[0], seqs[0] + 15))


def test_echo_of_a_log_key_prints_every_record_of_its_batches(fake_rig: str) -> None:
    lines = _echo(fake_rig, "log/plant", 40)
    assert {ln["via"] for ln in lines} == {f"{PREFIX}/log/plant"}
    keys = [ln["key"].removeprefix(PREFIX + "/") for ln in lines]
    assert set(keys) == {"plant/state", "plant/truth"}
    states = [ln["msg"]["seq"] for ln in lines if ln["key"].endswith("plant/state")]
    assert states == list(range(states[0], states[0] + len(states)))


def test_echo_of_everything_prints_each_message_once(fake_rig: str) -> None:
    lines = _echo(fake_rig, "**", 300)
    keys = {ln["key"].removeprefix(PREFIX + "/") for ln in lines}
    assert {"plant/state", "plant/truth", "sensor/sample"} <= keys
    assert not any(k.startswith("log/") for k in keys)  # batches decoded, not printed
    sequenced = [(ln["key"], ln["msg"]["seq"]) for ln in lines if "seq" in ln["msg"]]
    assert len(sequenced) == len(set(sequenced))  # no message twice (wire and batch)
    assert {ln.get("via") for ln in lines if ln["key"].endswith("plant/state")} == {None}


def test_echo_says_at_once_that_nobody_publishes_on_a_key_and_a_timeout_ends_it(
        fake_rig: str) -> None:
    s = watch.connect_reader(fake_rig)
    out, err = io.StringIO(), io.StringIO()
    t0 = time.monotonic()
    try:
        why, got = watch.echo(s, PREFIX, "no/such_key", count=3, timeout=watch.LOOK + 0.5,
                              out=out, err=err)
    finally:
        s.close()
    assert not got and why == f"--timeout {watch.LOOK + 0.5:g} s (0 messages)"
    assert time.monotonic() - t0 < watch.LOOK + 5  # the timeout, not a wait for Ctrl-C
    said = err.getvalue()
    assert f"nothing is published on {PREFIX}/no/such_key" in said
    assert "plant/state" in said and "log/plant" in said  # the keys the rig has
    assert out.getvalue() == ""


def test_echo_of_a_published_key_with_a_timeout_says_nothing_of_it(fake_rig: str) -> None:
    s = watch.connect_reader(fake_rig)
    out, err = io.StringIO(), io.StringIO()
    try:
        why, got = watch.echo(s, PREFIX, "plant/state", timeout=watch.LOOK + 0.2, out=out,
                              err=err)
    finally:
        s.close()
    assert got and why.startswith("--timeout") and err.getvalue() == ""
    assert len(out.getvalue().splitlines()) > 10


def test_topics_counts_keys_and_the_messages_inside_batches(fake_rig: str) -> None:
    s = watch.connect_reader(fake_rig)
    try:
        seen, alive = watch.watch_topics(s, PREFIX, 0.5)
    finally:
        s.close()
    assert alive == []  # a NodeRuntime declares its token only when it says ready
    state, sample = seen[f"{PREFIX}/plant/state"], seen[f"{PREFIX}/sensor/sample"]
    assert state.type_name(PREFIX) == "forcerig.JointState"
    assert state.encoding == "application/json"
    assert sample.via == f"{PREFIX}/log/sensor" and sample.count > 50
    assert 0.5 < sample.count / state.count < 2  # both one a step
    assert seen[f"{PREFIX}/log/plant"].type_name(PREFIX) == "forcerig.LogBatch"
    text = watch.format_topics(seen, alive, PREFIX, 0.5, "where")
    assert f"{PREFIX}/sensor/sample" in text and "(in log batches:" in text


def test_echo_refuses_what_is_no_key_expression() -> None:
    with pytest.raises(ConfigError, match="TOPIC 'a//b': not a Zenoh key expression"):
        watch.topic_key(PREFIX, "a//b")
    assert watch.topic_key(PREFIX, "plant/state") == f"{PREFIX}/plant/state"
    assert watch.topic_key(PREFIX, f"{PREFIX}/event/*") == f"{PREFIX}/event/*"


def test_schema_knows_which_logged_topics_travel_only_in_batches() -> None:
    assert schema.LOG_ONLY <= schema.LOGGED
