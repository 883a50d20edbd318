"""Every example a user can copy -- ``forcerig --help``'s and the docs' -- is run.

The examples are collected from the help's epilog and from the code blocks of README.md,
ARCHITECTURE.md and docs/*.md (a line that starts ``forcerig``, ``$ forcerig``,
``python -m forcerig.`` or ``python tests/``, with its ``\\`` continuations; the comment,
a trailing ``&`` and a ``; echo ...`` cut off). A ``python`` example that starts a program
of its own (a router, the external controller) is run by the test ``ELSEWHERE`` names.

Each goes through ``forcerig``'s own ``main`` as typed, placeholders filled in
(``HOST``/``ADDR`` 127.0.0.1, ``PORT`` 7447, ``NAME`` rig-a, ``/tmp/`` a test folder):
the commands that start nothing (predict, schema, paper --list, vcan status, sweep
--replot, the analysis of a log) run to their end and must exit 0; the ones that would
start a rig, a sweep, the paper, a node or a reader of a running rig run up to that
point -- their arguments, scenario, ``--set``/``--vary``/``--link`` values and options
all checked as the real command checks them -- and the function that would start the
processes is replaced by one that says it was reached. The processes themselves are the
other tests' (test_rig_runs, test_user_law, test_zenoh_setup, test_contract, ...).
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from forcerig.rig import cli

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "ARCHITECTURE.md", *sorted((ROOT / "docs").glob("*.md"))]
PLACEHOLDERS = {"HOST": "127.0.0.1", "ADDR": "127.0.0.1", "PORT": "7447", "NAME": "rig-a"}
_COMMAND = re.compile(r"^(?:\$ )?(?:forcerig (?:-|[a-z][a-z-]*\b)|python (?:-m forcerig\.|tests/))")
#: Examples that start a program of their own, run by the test named (as the docs show it)
ELSEWHERE = {"forcerig.bus.busproc": "test_live_rig.py",
             "tests/external_controller.py": "test_contract.py"}


def _code_lines(path: Path) -> Iterator[tuple[int, str]]:
    """(line number, text) of the lines in a Markdown file's code blocks (fenced, or
    indented by four spaces after a blank line)."""
    fenced, prev_blank, indented = False, True, False
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        indented = line.startswith("    ") and (prev_blank or indented) and not fenced
        if fenced or indented:
            yield i, line.strip()
        prev_blank = not line.strip()


def _commands(lines: Iterator[tuple[int, str]], where: str) -> Iterator[tuple[str, str]]:
    """(where:line, command) of the ``forcerig`` lines, continuations joined."""
    lines = iter(lines)
    for i, text in lines:
        if not _COMMAND.match(text):
            continue
        cmd = text.removeprefix("$ ")
        while cmd.endswith("\\"):
            cmd = cmd[:-1] + " " + next(lines)[1]
        yield f"{where}:{i}", cmd


def examples() -> list[tuple[str, str]]:
    """Every example: its place and the command as written."""
    found = list(_commands(((i, ln.strip()) for i, ln in
                            enumerate(cli.EXAMPLES.splitlines(), 1)), "forcerig --help"))
    for doc in DOCS:
        found += _commands(_code_lines(doc), doc.relative_to(ROOT).as_posix())
    return found


def argv_of(command: str, tmp: Path) -> list[str]:
    """The arguments after ``forcerig``, as a shell would pass them, placeholders filled."""
    command = command.split(";", 1)[0]  # "; echo exit $?"
    words = shlex.split(command, comments=True)
    words = [w for w in words[1:] if w != "&"]
    if words[:1] == ["-m"]:  # python -m forcerig.X ARGS: the module, then its ARGS
        words = words[1:]
    out = []
    for w in words:
        if m := re.fullmatch(r"\[(--?[\w-]+)\]", w):  # an optional flag written [--json]
            w = m[1]
        for k, v in PLACEHOLDERS.items():
            w = re.sub(rf"\b{k}\b", v, w)
        out.append(w.replace("/tmp/", f"{tmp}/"))
    return out


class Reached(Exception):  # noqa: N818 -- not an error: the example got where it starts things
    """The example reached the function that would start processes."""


def _stop_here(*_a: Any, **_k: Any) -> Any:
    raise Reached


STARTERS = [  # (module, attribute): where a command would start processes or connect
    ("forcerig.rig.experiments.experiment", "run_scenario"),
    ("forcerig.rig.experiments.demo", "run_demo"),
    ("forcerig.rig.experiments.sweep", "run_sweep"),
    ("forcerig.rig.experiments.paper", "run_paper"),
    ("forcerig.rig.experiments.replay", "replay"),
    ("forcerig.rig.recording.watch", "find_rig"),
    ("forcerig.plant.node", "main"),
    ("forcerig.sensor.node", "main"),
    ("forcerig.controller.node", "main"),
]

EXAMPLES = examples()
#: What an example reads that a run makes: these examples run with a real log or sweep
NEEDS_RUN = ("runs/III-1.mcap", "runs/demo/", "runs/sweep-")



def _needs_run(command: str) -> bool:
    return any(n in w for w in argv_of(command, Path("/tmp")) for n in NEEDS_RUN)


def _param(where: str, command: str) -> Any:
    slow = _needs_run(command)
    return pytest.param(where, command, id=where, marks=[pytest.mark.slow] if slow else [])


@pytest.fixture(scope="session")
def made_by_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A short III-1 log and a two-point sweep, made by the real commands (once)."""
    import subprocess
    import sys

    d = tmp_path_factory.mktemp("made")
    rig = [sys.executable, "-m", "forcerig.rig.cli"]
    # too short to settle, so III-1's verdict is not the point (exit 1): the log is
    subprocess.run([*rig, "run", "III-1", "--set", "run.duration=0.3", "--out",
                    str(d / "III-1.mcap"), "--no-progress"], cwd=d, timeout=300)
    subprocess.run([*rig, "sweep", "sweep-direct", "--vary", "controller.k_f=0.5,1.5",
                    "--set", "run.duration=0.3", "--out", str(d / "sweep"), "--no-progress"],
                   check=True, cwd=d, timeout=300)
    assert (d / "III-1.mcap").is_file() and (d / "sweep" / "sweep.json").is_file()
    return {"log": d / "III-1.mcap", "sweep": d / "sweep"}


def _install_example_law(site: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The example law's package as pip would leave it, for the examples that name it: its
    source on the path and its entry point (the slow tests of test_user_law install it
    with pip into a venv of its own)."""
    import tomllib

    proj = ROOT / "examples" / "forcerig-pi-force"
    meta = tomllib.loads((proj / "pyproject.toml").read_text())["project"]
    info = site / f"{meta['name'].replace('-', '_')}-{meta['version']}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {meta['name']}\n"
                                   f"Version: {meta['version']}\n")
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items())
        for group, eps in meta["entry-points"].items()))
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.syspath_prepend(str(proj / "src"))


def test_the_examples_are_found() -> None:
    """The collection itself: the help's and the docs' examples, none left out by a typo
    in the pattern (each subcommand the help lists has at least one example)."""
    subs = {argv_of(c, Path("/x"))[0] for _w, c in EXAMPLES}
    assert {"forcerig.rig.recording.viz", *ELSEWHERE} <= subs
    assert len(EXAMPLES) >= 30
    assert {"run", "demo", "sweep", "predict", "analyse", "paper", "node", "topics",
            "echo", "schema"} <= subs


@pytest.mark.parametrize(("where", "command"), [_param(w, c) for w, c in EXAMPLES])
def test_an_example_runs_as_written(
        where: str, command: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        request: pytest.FixtureRequest) -> None:
    import importlib

    from forcerig.rig import scenario

    # what the examples name, in the folder they run in: the repo's examples, a node's
    # --config-json (as the orchestrator writes it), and the logs and sweep runs make
    work = tmp_path / "work"
    (work / "runs" / "demo").mkdir(parents=True)
    (work / "examples").symlink_to(ROOT / "examples")
    (work / "cfg.json").write_text(scenario.load("III-1").to_json())
    if _needs_run(command):
        made = request.getfixturevalue("made_by_runs")
        for name in ("III-1.mcap", "demo/direct-stable.mcap"):
            (work / "runs" / name).symlink_to(made["log"])
        (work / "runs" / "sweep-sweep-direct").symlink_to(made["sweep"], True)
    if "pi-force" in command:
        _install_example_law(tmp_path / "site", monkeypatch)
    monkeypatch.chdir(work)
    for mod, attr in STARTERS:
        monkeypatch.setattr(importlib.import_module(mod), attr, _stop_here)
    argv = argv_of(command, tmp_path)
    if argv[0] in ELSEWHERE:
        assert argv[0] in (Path(__file__).parent / ELSEWHERE[argv[0]]).read_text()
        return
    main = cli.main
    if argv[0].startswith("forcerig."):  # python -m forcerig.X
        main, argv = importlib.import_module(argv[0]).main, argv[1:]
    try:
        code = main(argv)
    except Reached:
        return
    except SystemExit as exc:  # argparse refused it
        pytest.fail(f"{where}: {command!r}: argparse exit {exc.code}")
    assert code == 0, f"{where}: {command!r} exited {code}"
