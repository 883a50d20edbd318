"""``./dev check``: the system packages the project needs, found or named.

A fresh Debian 12 lacks two of them: python3-venv (Debian's python3 has no ensurepip)
and libgl1 (dartpy links libGL and libX11). ``./dev setup`` installs them as root and
otherwise names them; ``./dev check`` only says.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _check(env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(ROOT / "dev"), "check"], capture_output=True,
                          text=True, timeout=60, env=env)


def test_dev_check_finds_what_this_machine_has() -> None:
    p = _check(dict(os.environ))
    assert p.returncode == 0, p.stdout + p.stderr
    assert "system packages: all there" in p.stdout


def test_dev_check_names_each_missing_package(tmp_path: Path) -> None:
    """A python without ensurepip and no libGL known to the loader: both named, exit 1."""
    stub_py = tmp_path / "python3"
    stub_py.write_text("#!/bin/sh\nexit 1\n")  # `import ensurepip` fails
    ldconfig = tmp_path / "ldconfig"
    ldconfig.write_text("#!/bin/sh\necho '1 libs found in cache'\n")  # no libGL.so.1
    for f in (stub_py, ldconfig):
        f.chmod(0o755)
    env = dict(os.environ, PYTHON=str(stub_py), PATH=f"{tmp_path}:{os.environ['PATH']}")
    p = _check(env)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "missing system packages: python3-venv libgl1" in p.stdout
    assert "apt-get install python3-venv libgl1" in p.stdout


def test_dev_setup_without_root_names_the_packages_and_stops(tmp_path: Path) -> None:
    """Not root: nothing is installed, the packages and the command are named, exit 1.

    (``./dev`` runs in the repo, whose .venv this test leaves alone: it stops first.)"""
    stubs = {"python3": "exit 1", "ldconfig": "echo '1 libs found in cache'", "id": "echo 1000"}
    for name, body in stubs.items():
        (tmp_path / name).write_text(f"#!/bin/sh\n{body}\n")
        (tmp_path / name).chmod(0o755)
    env = dict(os.environ, PYTHON=str(tmp_path / "python3"),
               PATH=f"{tmp_path}:{os.environ['PATH']}")
    p = subprocess.run(["bash", str(ROOT / "dev"), "setup"], capture_output=True, text=True,
                       timeout=60, env=env)
    # python3-venv is needed (and checked) only while .venv is still to be made
    want = "libgl1" if (ROOT / ".venv" / "bin" / "python").exists() else "python3-venv libgl1"
    assert p.returncode == 1, p.stdout + p.stderr
    assert f"missing system packages: {want} --" in p.stderr
    assert f"apt-get install {want})" in p.stderr
    assert "installing" not in p.stdout  # neither apt-get nor pip ran


def _fake_checkout(tmp_path: Path, pip_body: str) -> Path:
    """A copy of ``./dev`` beside a pyproject.toml and a .venv whose python is a stub that
    stands for pip (what it prints, how it ends): the set-up's own output, without pip."""
    shutil.copy(ROOT / "dev", tmp_path / "dev")
    (tmp_path / "pyproject.toml").write_text("[project]\nname = 'x'\n")
    py = tmp_path / ".venv" / "bin" / "python"
    py.parent.mkdir(parents=True)
    py.write_text(f"#!/bin/sh\n{pip_body}\n")
    py.chmod(0o755)
    return tmp_path


NOISY_PIP = """echo "Collecting numpy"
echo "  Please be careful with folders in your working directory with the same name" >&2
echo "Successfully installed numpy-2.0" """


def test_the_first_set_up_reads_as_its_steps_with_pips_output_in_a_log(tmp_path: Path) -> None:
    co = _fake_checkout(tmp_path, NOISY_PIP)
    p = subprocess.run(["bash", str(co / "dev"), "setup"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stderr == ""
    lines = p.stdout.splitlines()
    assert all(ln.startswith("[dev]") for ln in lines), p.stdout
    assert ".venv/install.log" in lines[0] and lines[-1] == "[dev] set up: .venv/bin/forcerig"
    assert sum(ln.endswith(" s)") and "... done (" in ln for ln in lines) == 2
    log = (co / ".venv" / "install.log").read_text()
    assert "Please be careful" in log and log.count("Successfully installed") == 2


def test_a_failing_pip_in_the_set_up_shows_the_end_of_its_log_and_stops(tmp_path: Path) -> None:
    co = _fake_checkout(tmp_path, 'echo "ERROR: No matching distribution for dartpy" >&2\nexit 1')
    p = subprocess.run(["bash", str(co / "dev"), "setup"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 1
    assert "... FAILED" in p.stdout
    assert "the end of .venv/install.log:" in p.stderr
    assert "No matching distribution for dartpy" in p.stderr
    assert not (co / ".venv" / ".forcerig-installed").exists()  # it tries again next time
