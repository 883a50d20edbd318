"""The bad-input corpus: every case a user can type wrong exits 2 with a message that
names the file or flag, the value and what is allowed -- no traceback, nothing left
running."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


def _corpus(tmp: Path) -> dict[str, tuple[list[str], list[str]]]:
    """case -> (the command's arguments, fragments its error must hold)."""
    (tmp / "dir.toml").mkdir()
    (tmp / "latin1.toml").write_bytes(b"\xff\xfe[run]\nduration = 1\n")
    (tmp / "empty.toml").write_text("")
    (tmp / "half.toml").write_text("[run\nduration = 1\n")
    (tmp / "a_file").write_text("x")
    return {
        "scenario is a directory": (["predict", str(tmp / "dir.toml")],
                                    ["dir.toml", "is a directory"]),
        "scenario not UTF-8": (["predict", str(tmp / "latin1.toml")],
                               ["latin1.toml", "not UTF-8"]),
        "scenario empty": (["predict", str(tmp / "empty.toml")],
                           ["empty.toml", "empty", "run, plant"]),
        "scenario not TOML": (["predict", str(tmp / "half.toml")],
                              ["half.toml", "not valid TOML"]),
        "no such scenario": (["predict", "III-9"], ["III-9", "known:", "III-1"]),
        "huge link delay": (["predict", "III-1", "--link", "command.delay=1e9s"],
                            ["command.delay", "at most 1 s"]),
        "bad link field": (["predict", "III-1", "--link", "command.lag=1ms"],
                           ["lag", "allowed"]),
        "duration of ages": (["predict", "III-1", "--set", "run.duration=1e12"],
                             ["run.duration", "1000000000000.0", "(0, 86400]"]),
        "negative seed": (["predict", "III-1", "--set", "run.seed=-1"],
                          ["run.seed", "-1", "an integer >= 0"]),
        "unknown key": (["predict", "III-1", "--set", "plant.nope=1"],
                        ["plant.nope", "allowed in [plant]", "q0"]),
        "bad law": (["predict", "III-1", "--set", "controller.law=pid"],
                    ["controller.law", "'pid'", "joint_pd", "force_integral"]),
        "out is a directory": (["run", "III-1", "--out", str(tmp)],
                               ["--out", str(tmp), "is a directory"]),
        "out under a file": (["run", "III-1", "--out", str(tmp / "a_file" / "x.mcap")],
                             ["--out", "a_file", "not a directory"]),
        "port out of range": (["run", "III-1", "--port", "99999"],
                              ["--port", "99999", "0..65535"]),
        "port not a number": (["run", "III-1", "--port", "http"], ["--port", "'http'"]),
        "bogus CAN bus": (["run", "III-1", "--can", "bogus"],
                          ["--can", "'bogus'", "socketcan:IFACE", "loopback"]),
        "bogus CAN for demo": (["demo", "--can", "vcan0"], ["--can", "'vcan0'"]),
        "unknown row": (["paper", "--only", "VII-1"], ["VII-1", "not a row", "III-1"]),
        "prefix with a slash": (["run", "III-1", "--prefix", "a/b"],
                                ["--prefix", "'a/b'", "not a Zenoh key chunk"]),
        "prefix wildcard for demo": (["demo", "--prefix", "rig*"], ["--prefix", "'rig*'"]),
        "foxglove host name": (["run", "III-1", "--foxglove", "localhost:8765"],
                               ["--foxglove", "'localhost:8765'", "HOST:PORT"]),
        "foxglove off loopback": (["demo", "--foxglove", "192.0.2.1:8765"],
                                  ["--foxglove", "not a loopback address", "--listen"]),
        "viz rate too high": (["predict", "III-1", "--set", "run.viz_rate=5000"],
                              ["run.viz_rate", "5000"]),
        "remote router": (["run", "III-1", "--router", "tcp/10.0.0.5:7447"],
                          ["--router tcp/10.0.0.5:7447", "not on loopback", "--allow-remote"]),
        "router not an endpoint": (["demo", "--router", "10.0.0.5"],
                                   ["--router", "'10.0.0.5'", "tcp/HOST:PORT"]),
        "router and port": (["run", "III-1", "--router", "tcp/127.0.0.1:7447", "--port", "7448"],
                            ["--router tcp/127.0.0.1:7447", "--port"]),
        "listen on port 0": (["run", "III-1", "--listen", "tcp/127.0.0.2:0"],
                             ["--listen", "tcp/127.0.0.2:0", "give the port"]),
        "node joins a remote router": (["node", "plant", "--connect", "tcp/10.0.0.5:7447",
                                        "--scenario", "III-1"],
                                       ["--connect tcp/10.0.0.5:7447", "--allow-remote"]),
        "node of a missing config": (["node", "plant", "--connect", "tcp/127.0.0.1:9",
                                      "--config-json", "missing.json"],
                                     ["--config-json missing.json", "No such file"]),
        "topics with no rig running": (["topics"], ["no running rig found", "--port"]),
        "echo of no key expression": (["echo", "a//b", "--port", "7447"],
                                      ["TOPIC 'a//b'", "not a Zenoh key expression"]),
    }


@pytest.mark.slow  # a process of the command line per bad input
def test_every_bad_input_exits_2_naming_what_is_wrong(tmp_path: Path, no_leftovers: None
                                                      ) -> None:
    bad = []
    for case, (args, fragments) in _corpus(tmp_path).items():
        r = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", *args], cwd=tmp_path,
                           capture_output=True, text=True, timeout=120)
        text = r.stdout + r.stderr
        missing = [f for f in fragments if f not in text]
        if r.returncode != 2 or "Traceback" in text or missing:
            bad.append(f"{case}: exit {r.returncode}, missing {missing}: {text[-400:]}")
    assert not bad, "\n".join(bad)
    assert not list(tmp_path.glob("**/*.mcap"))  # nothing ran


@pytest.mark.parametrize("spec", ["vcan0", "socketcan:", "loopback:10.0.0.1:5",
                                  "virtual:", "loopback:127.0.0.1:0"])
def test_a_can_spec_of_a_wrong_form_is_refused_before_anything_starts(spec: str) -> None:
    r = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1", "--can",
                        spec], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--can" in r.stderr and "Traceback" not in r.stderr
