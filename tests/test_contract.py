"""The exported wire contract (forcerig schema), and a controller written from it alone."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from forcerig.bus.wire import schema
from forcerig.bus.wire.session import zenoh_config, zenoh_settings
from forcerig.rig import contract
from forcerig.rig.cli import main as cli
from forcerig.rig.metrics.analysis import read_log
from forcerig.sensor import protocol

SCRIPT = Path(__file__).with_name("external_controller.py")


def test_every_key_of_the_schema_is_in_the_contract() -> None:
    keys = {k.key.replace("/<node>", "") for k in contract.KEYS}
    assert set(schema.TOPICS) <= keys
    assert {schema.LOG, schema.RECORDER_SEEN, f"{schema.ALIVE}/orchestrator"} <= keys
    payloads = {k.payload for k in contract.KEYS}
    assert {m.TYPE for m in schema.TOPICS.values()} <= payloads


def test_the_export_holds_the_rigs_own_schemas_dbc_and_settings(tmp_path: Path) -> None:
    assert cli(["schema", "--out", str(tmp_path / "c"), "--prefix", "rig-a"]) == 0
    out = tmp_path / "c"
    doc = json.loads((out / "keys.json").read_text())
    assert doc["prefix"] == "rig-a"
    assert all(k["key_expr"].startswith("rig-a/") for k in doc["keys"])
    for m in schema.BY_TYPE.values():
        assert json.loads((out / doc["messages"][m.TYPE]).read_text()) == m.json_schema()
    assert (out / doc["can"]["dbc"]).read_bytes() == protocol.DBC_PATH.read_bytes()
    # the settings the rig's own sessions are built from
    assert doc["zenoh"] == zenoh_settings("peer", connect=[contract.EXAMPLE_ENDPOINT],
                                          listen=["tcp/127.0.0.1:0"])
    assert doc["zenoh"]["scouting/multicast/enabled"] is False
    zenoh_config("peer", connect=[contract.EXAMPLE_ENDPOINT])  # they make a config
    readme = (out / "README.md").read_text()
    assert "rig-a/controller/command" in readme and "<QIBBBB8s" in readme


def test_schema_prints_the_contract_and_refuses_a_file_as_its_folder(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["schema", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["prefix"] == schema.PREFIX
    (tmp_path / "f").write_text("")
    assert cli(["schema", "--out", str(tmp_path / "f")]) == 2
    assert "not a folder" in capsys.readouterr().err


def _without_forcerig(script: Path, args: list[str]) -> list[str]:
    """A python command running ``script`` where ``import forcerig`` fails."""
    boot = ("import runpy, sys; sys.modules['forcerig'] = None; "
            f"sys.argv = [{str(script)!r}, *{args!r}]; "
            f"runpy.run_path({str(script)!r}, run_name='__main__')")
    return [sys.executable, "-c", boot]


@pytest.mark.slow
def test_a_controller_written_from_the_contract_alone_drives_the_rig(
        tmp_path: Path, forcerig_run: Callable[..., Any], no_leftovers: None) -> None:
    """``forcerig run --external controller`` with tests/external_controller.py (zenoh,
    python-can and cantools only) in the controller's place: every state is answered, the
    log is whole, the wrench it decoded from CAN is the sensor's, its CAN tare reached the
    sensor, and its PID holds the arm at the set point."""
    assert cli(["schema", "--out", str(tmp_path / "contract")]) == 0
    out, record = tmp_path / "run.mcap", tmp_path / "decoded.json"
    q_d = [0.0, 0.6, 2.6, 0.0, 0.6, 0.0]  # III-1's set point and start
    rig = forcerig_run(["III-1", "--set", "disturbance.kind=none",
                        "--external", "controller", "--out", str(out), "--no-progress"])
    rig.wait_ready(node_cmd=lambda _name, endpoint, can: _without_forcerig(SCRIPT, [
        "--contract", str(tmp_path / "contract"), "--connect", endpoint, "--can", can,
        "--q-d", ",".join(map(str, q_d)), "--record", str(record)]))
    stdout, stderr = rig.p.communicate(timeout=300)
    node_out = rig.node.communicate(timeout=30)[0]
    print(stdout, stderr[-3000:], node_out, sep="\n")
    assert rig.node.returncode == 0, node_out
    got = json.loads(record.read_text())
    assert got["forcerig_imported"] == []

    log = read_log(out)
    states, cmds = log.get("plant/state"), log.get("controller/command")
    n = 3000  # III-1: 3 s at 1 kHz
    assert [s["step"] for s in states] == list(range(n + 1))
    assert [c["step"] for c in cmds] == list(range(len(cmds))) and len(cmds) >= n
    assert [c["seq"] for c in cmds] == list(range(len(cmds)))
    stats = {s["node"]: s for s in log.get("stats")}
    assert stats["controller"]["counters"]["sent_controller_command"] == len(cmds)
    assert "controller" in {e.node for e in log.events("done")}
    # the plant applied every external command, as it does the rig's own controller's: the
    # state of step k says it was reached with the command that answered state k - 2
    assert all(s["mode"] == "run" and (s["cmd_step"], s["cmd_seq"]) == (s["step"] - 2,) * 2
               for s in states[2:])

    # what it decoded from the CAN frames is what the sensor sent, sample by sample
    sent = {s["sample"]: s for s in log.get("sensor/sample")}
    decoded = got["samples"]
    assert len(decoded) >= 0.9 * len(sent) > 0
    for d in decoded:
        s = sent[d["sample"]]
        assert d["status"] == s["status"]
        assert d["wrench_S"] == pytest.approx(s["wrench_S"], abs=1e-9)
    # its FT_CMD BIAS reached the sensor: the later samples say tared (status bit 2)
    assert sent[max(sent)]["status"] & 4

    # its own law holds the arm: the integral takes out gravity
    q_end = states[-1]["q"]
    assert max(abs(a - b) for a, b in zip(q_end, q_d, strict=True)) < 1e-3
    assert rig.p.returncode == 0, stdout
