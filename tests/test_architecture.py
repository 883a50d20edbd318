"""The architecture, checked: the layers of pyproject.toml and no import cycle anywhere.

import-linter (grimp) builds its import graph from the package's files on disk; in this
repository the subpackages of ``forcerig`` live in folders of their own (plant/, bus/...,
mapped by ``[tool.setuptools.package-dir]``), so the checks run on a copy laid out as
the wheel installs it, built from that same mapping.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Strongly connected components of the module import graph (every import, those inside
#: functions too, but not those under TYPE_CHECKING), as JSON lists of module names.
_CYCLES = """
import json, sys
import grimp
g = grimp.build_graph("forcerig", exclude_type_checking_imports=True)
index, low, stack, on, comps, n = {}, {}, [], set(), [], [0]
sys.setrecursionlimit(10000)
def visit(v):
    index[v] = low[v] = n[0]; n[0] += 1; stack.append(v); on.add(v)
    for w in g.find_modules_directly_imported_by(v):
        if w not in index:
            visit(w); low[v] = min(low[v], low[w])
        elif w in on:
            low[v] = min(low[v], index[w])
    if low[v] == index[v]:
        comp = []
        while True:
            w = stack.pop(); on.discard(w); comp.append(w)
            if w == v: break
        if len(comp) > 1: comps.append(sorted(comp))
for v in sorted(g.modules):
    if v not in index: visit(v)
print(json.dumps(comps))
"""


@pytest.fixture(scope="module")
def layout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the package's modules, laid out as installed (forcerig/bus/..., ...)."""
    tree = tmp_path_factory.mktemp("layout")
    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-dir"]
    for package, folder in mapping.items():
        dst = tree.joinpath(*package.split("."))
        dst.mkdir(parents=True, exist_ok=True)
        for f in (ROOT / folder).rglob("*.py"):  # with its own subpackages (rig/cli/, ...)
            to = dst / f.relative_to(ROOT / folder)
            to.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(f, to)
    return tree


def _in(tree: Path, *cmd: str) -> subprocess.CompletedProcess:
    # run from the copy: the package found first is the copy, not the editable install
    return subprocess.run(list(cmd), cwd=tree, capture_output=True, text=True, timeout=300,
                          env={"PATH": str(Path(sys.executable).parent), "PYTHONPATH": str(tree)})


def test_imports_keep_to_the_layers_of_pyproject(layout: Path) -> None:
    r = _in(layout, str(Path(sys.executable).parent / "lint-imports"), "--config",
            str(ROOT / "pyproject.toml"), "--no-cache")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "15 kept, 0 broken" in r.stdout


def test_no_import_cycles_between_files(layout: Path) -> None:
    r = _in(layout, sys.executable, "-c", _CYCLES)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == []


def test_the_checks_see_the_whole_package(layout: Path) -> None:
    # a copy that missed a subpackage would pass every contract vacuously
    r = _in(layout, sys.executable, "-c",
            "import grimp; g = grimp.build_graph('forcerig'); print(len(g.modules))")
    assert r.returncode == 0, r.stderr
    on_disk = sum(1 for p in layout.rglob("*.py"))
    assert int(r.stdout) >= on_disk - 1 > 50


def test_predicting_loads_no_transport_simulator_or_log_reader(tmp_path: Path) -> None:
    # forcerig predict is a pure calculation: no Zenoh, CAN, DART or MCAP behind it
    code = ("import sys, io, contextlib\n"
            "from forcerig.rig.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    rc = main(['predict', 'III-1'])\n"
            "print(rc, *[m for m in ('zenoh', 'can', 'cantools', 'dartpy', 'mcap')"
            " if m in sys.modules])\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["0"]
