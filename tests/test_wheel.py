"""The built wheel: one package, its data inside, and it runs from any folder.

Builds the wheel of this repository, installs it (and nothing else of the project) in a
fresh venv, then runs ``forcerig`` from a folder that is not the repository. The venv
borrows the dependencies (DART, Zenoh, numpy...) of the test's own environment through a
``.pth`` line, so nothing is downloaded but the build backend (pip's cache has it after
``./dev setup``); the project itself comes only from the wheel: the source tree is not on
its path, and the editable install's import hook is not active there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory: pytest.TempPathFactory,
              venv_borrowing_deps: Callable[..., Path]) -> tuple[Path, Path]:
    """(the wheel, a venv with only that wheel of the project installed)."""
    tmp = tmp_path_factory.mktemp("wheel")
    # built from a copy: a build in place would leave build/ and *.egg-info in the tree
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "runs", "build", "*.egg-info", "__pycache__", ".*_cache"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w",
                    str(tmp / "dist"), str(src)], check=True, timeout=600)
    (whl,) = (tmp / "dist").glob("forcerig-*.whl")
    venv = tmp / "venv"
    # the dependencies borrowed, but not the editable install: the project must come from
    # the wheel alone
    venv_borrowing_deps(venv, editable=False)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"),
                    "install", "--quiet", "--no-deps", "--no-index", str(whl)], check=True,
                   timeout=300)
    return whl, venv


def _run(venv: Path, cwd: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run(list(args), cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def test_the_wheel_is_one_package_with_its_data(wheel_env: tuple[Path, Path]) -> None:
    whl, _ = wheel_env
    names = zipfile.ZipFile(whl).namelist()
    tops = {n.split("/", 1)[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"forcerig"}
    for data in ("forcerig/scenarios/III-1.toml", "forcerig/scenarios/demo.toml",
                 "forcerig/scenarios/panda/demo.toml", "forcerig/scenarios/panda/III-1.toml",
                 "forcerig/plant/puma560.urdf", "forcerig/plant/panda.urdf",
                 "forcerig/sensor/ft_sensor.dbc"):
        assert data in names
    for pkg in ("bus", "plant", "sensor", "controller", "rig", "controller/section3",
                "controller/lawbook"):
        assert f"forcerig/{pkg}/__init__.py" in names


def test_the_installed_wheel_runs_from_any_folder(wheel_env: tuple[Path, Path],
                                                  tmp_path: Path) -> None:
    _, venv = wheel_env
    where = _run(venv, tmp_path, "python", "-c",
                 "import forcerig, forcerig.bus, importlib.util as u; "
                 "print(forcerig.__file__); print(u.find_spec('bus'))")
    assert where.returncode == 0, where.stderr
    origin, top_bus = where.stdout.split()
    assert Path(origin).is_relative_to(venv) and top_bus == "None"  # no top-level 'bus'
    ver = _run(venv, tmp_path, "forcerig", "--version")
    assert ver.returncode == 0 and ver.stdout.startswith("forcerig ")
    pred = _run(venv, tmp_path, "forcerig", "predict", "III-1")
    assert pred.returncode == 0, pred.stderr
    assert "III-1" in pred.stdout and "theta_ss" in pred.stdout
    run = _run(venv, tmp_path, "forcerig", "run", "III-1", "--out", "r.mcap",
               "--no-progress", "--json", timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    report = json.loads(run.stdout)
    assert report["id"] == "III-1" and report["ok"], report
    assert report["checks"] and {c["verdict"] for c in report["checks"]} == {"agrees"}
    assert (tmp_path / "r.mcap").stat().st_size > 0
