"""The run's set-up (rig.launch.setup.Setup), the orchestrator's clean-up on one ExitStack,
and the rule that nothing below the command line names a flag: it says ``option.NAME``,
and the command line says its own flag for it."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import pytest

from forcerig.errors import BusError, ConfigError, RigTimeoutError
from forcerig.rig import scenario
from forcerig.rig.cli import build_parser, main
from forcerig.rig.cli.options import OPTION, flags_named, parser_flags
from forcerig.rig.launch import orchestrator as orch_mod
from forcerig.rig.launch.hosts import Netem
from forcerig.rig.launch.orchestrator import Orchestrator
from forcerig.rig.launch.setup import Setup
from forcerig.rig.metrics.analysis import read_log

ROOT = Path(__file__).resolve().parents[1]
FLAGS = parser_flags(build_parser())
#: the code below the command line: every package but rig/cli/
BELOW_CLI = [f for d in ("bus", "plant", "sensor", "controller", "forcerig", "rig")
             for f in sorted((ROOT / d).rglob("*.py")) if f.parent.name != "cli"]


def _strings_of_raises(path: Path) -> list[tuple[int, str]]:
    """Every string literal in a ``raise`` statement of ``path`` (f-strings' parts too)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Raise):
            out += [(node.lineno, s.value) for s in ast.walk(node)
                    if isinstance(s, ast.Constant) and isinstance(s.value, str)]
    return out


def test_no_error_below_the_cli_names_a_flag() -> None:
    flag = re.compile(r"--[a-z][a-z-]*")
    found = [f"{p.relative_to(ROOT)}:{line}: {f}" for p in BELOW_CLI
             for line, s in _strings_of_raises(p) for f in flag.findall(s) if f in FLAGS]
    assert not found, "\n".join(found)


def test_every_option_named_below_the_cli_is_one_the_cli_can_say() -> None:
    fields = {f.name for f in dataclasses.fields(Setup)}
    named = {m for p in BELOW_CLI for m in OPTION.findall(p.read_text())}
    assert named, "the scan found no option.NAME at all"
    unsaid = sorted(n for n in named
                    if f"--{n.replace('_', '-')}" not in FLAGS and n not in fields)
    assert not unsaid, unsaid


def test_the_cli_says_its_flags_for_options() -> None:
    text = "option.router tcp/x:1: set option.allow_remote; option.hosts_attach stays"
    assert flags_named(text, FLAGS) == ("--router tcp/x:1: set --allow-remote; "
                                        "option.hosts_attach stays")


@pytest.mark.parametrize(("kw", "names"), [
    ({"router": "tcp/127.0.0.1:7447", "port": 7448}, ["option.router", "option.port"]),
    ({"hosts": "docker"}, ["option.hosts", "allowed: netns"]),
    ({"hosts": "netns", "listen": ("tcp/127.0.0.2:7448",)}, ["option.hosts", "option.listen"]),
    ({"netem": {"plant": Netem(delay=0.01)}}, ["option.netem", "option.hosts netns"]),
    ({"external": ("arm",)}, ["option.external", "allowed: plant, sensor, controller"]),
    ({"router_host": "switch"}, ["option.router_host", "allowed: rig, plant, controller"]),
    ({"prefix": "a/b"}, ["option.prefix", "not a Zenoh key chunk"]),
])
def test_a_setup_refuses_what_cannot_go_together(kw: dict, names: list[str]) -> None:
    with pytest.raises(ConfigError) as e:
        Setup(**kw)
    for n in names:
        assert n in str(e.value), str(e.value)
    assert "--" not in str(e.value)


def test_a_setup_is_frozen_and_checked_again_when_changed() -> None:
    s = Setup(listen=["tcp/127.0.0.1:7448"], netem={})  # type: ignore[arg-type]
    assert s.listen == ("tcp/127.0.0.1:7448",)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.port = 1  # type: ignore[misc]
    with pytest.raises(TypeError):
        Setup(hosts="netns", netem={"plant": Netem()}).netem["controller"] = Netem()  # type: ignore[index]
    with pytest.raises(ConfigError, match=r"option\.router"):
        s.replace(router="tcp/127.0.0.1:7447")


def test_the_command_line_says_the_flags(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "III-1", "--router", "tcp/127.0.0.1:7447", "--port", "7448"]) == 2
    err = capsys.readouterr().err
    assert "--router" in err and "--port and --listen" in err and "option." not in err


def test_a_set_up_cut_short_releases_what_it_took(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # the session cannot be opened: the bus process already started is stopped, the log is
    # finished and says why, and the run says so (no child was spawned)
    def no_session(*_a: object, **_k: object) -> None:
        raise BusError("no session today")

    monkeypatch.setattr(orch_mod, "open_session", no_session)
    s = scenario.load("III-1", {"run.duration": 0.1})
    orch = Orchestrator(s, tmp_path / "cut.mcap", progress=False)
    res = orch.run()
    assert not res.ok and "no session today" in res.failure
    assert orch.hub is not None and orch.hub.poll() is not None  # the bus process is gone
    assert not orch.children
    log = read_log(tmp_path / "cut.mcap")
    assert not log.damage
    assert "no session today" in log.metadata["failure"]["reason"]


@pytest.mark.slow
def test_a_run_cut_short_after_its_children_started_leaves_none(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the nodes are up when the set-up fails: each child's own clean-up stops it (by its
    # PID), the stop is begun once for all, the bus process and the session go after them
    def not_ready(self: Orchestrator) -> None:
        raise RigTimeoutError("not ready (injected)")

    monkeypatch.setattr(Orchestrator, "_wait_ready", not_ready)
    s = scenario.load("III-1", {"run.duration": 0.1})
    orch = Orchestrator(s, tmp_path / "cut.mcap", progress=False)
    res = orch.run()
    assert not res.ok and "not ready (injected)" in res.failure
    assert set(orch.children) == {"plant", "sensor", "controller"}
    assert all(p.poll() is not None for p in orch.children.values())
    assert orch.hub is not None and orch.hub.poll() is not None
    assert "not ready (injected)" in read_log(tmp_path / "cut.mcap").metadata["failure"][
        "reason"]
