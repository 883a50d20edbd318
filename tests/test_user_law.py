"""A law of the user's own: the law book finds it, runs it, logs, analyses, sweeps and
judges it -- and refuses a bad one with an error naming it.

The fast tests load laws from a module written into the test's folder
(``controller.law = "module:Class"``). The slow ones install the example package
(``examples/forcerig-pi-force``, copied outside the repository) and a package of broken
laws into a fresh venv outside the repository, and run ``forcerig`` from there: the law
comes from the user's package alone, by its entry point.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from forcerig.controller import lawbook
from forcerig.controller.config import PAPER_LAWS
from forcerig.controller.lawbook import ControlLaw, LawInput, LawOutput
from forcerig.controller.lawbook import find as lawfind
from forcerig.errors import ConfigError, LawError
from forcerig.rig import scenario

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "forcerig-pi-force"

LAWS = '''
import math
import msgspec
import numpy as np
from forcerig.controller.lawbook import ControlLaw, LawOutput


class Gains(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    kd: float = 1.0
    n: int = 3


class Damper(ControlLaw):
    """Gravity plus joint damping: a free-space law of the user's own."""
    name = "damper"
    Config = Gains

    def step(self, x):
        m = self.ctx.model
        return LawOutput(m.gravity(x.q) - self.params.kd * x.dq)


class NoStep(ControlLaw):
    name = "no_step"


class WrongStep(ControlLaw):
    name = "wrong_step"

    def step(self):
        return None


class NotALaw:
    def step(self, x):
        return None


class BadConfig(Damper):
    Config = dict


class NaNAfter(Damper):
    def step(self, x):
        out = super().step(x)
        return LawOutput(out.tau * math.nan) if x.step >= 5 else out


class Raises(Damper):
    def __init__(self, params, ctx):
        raise RuntimeError("no gains today")


class PlainTheory(Damper):
    def theory(self, params, scen):
        return None


class BadTheory(Damper):
    @classmethod
    def theory(cls, params, scen):
        return {"stable": "yes"}
'''


@pytest.fixture
def user_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A module of laws of the user's own, importable as ``userlaws``."""
    (tmp_path / "userlaws.py").write_text(LAWS)
    (tmp_path / "brokenlaws.py").write_text("import no_such_package_here\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "userlaws"
    for name in ("userlaws", "brokenlaws"):
        sys.modules.pop(name, None)


def _load(law: str, **params: object) -> scenario.Scenario:
    over: dict[str, object] = {"controller.law": law}
    over.update({f"controller.params.{k}": v for k, v in params.items()})
    return scenario.load("III-1", over)


def test_the_papers_laws_are_in_the_book_by_name_with_their_equations() -> None:
    assert lawfind.known_laws()[:len(PAPER_LAWS)] == list(PAPER_LAWS)
    for name in PAPER_LAWS:
        cls = lawfind.law_class(name)
        assert cls.name == name and cls.equation.startswith("(")
        assert cls.contact == name.startswith("force_")


def test_a_law_of_a_module_of_ones_own_loads_with_its_params(user_module: str) -> None:
    s = _load(f"{user_module}:Damper", kd=2.5)
    assert s.controller.params == {"kd": 2.5}
    cls = lawfind.law_class(s.controller.law)
    assert lawfind.law_params(cls, s.controller.params, s.controller.law).kd == 2.5


@pytest.mark.parametrize(("law", "params", "key", "words"), [
    ("no_such_law", {}, "controller.law", "no such law; known: joint_pd"),
    ("brokenlaws:X", {}, "controller.law", "cannot import brokenlaws: ModuleNotFoundError"),
    ("userlaws:Missing", {}, "controller.law", "has no Missing"),
    ("userlaws:NotALaw", {}, "controller.law", "is not a subclass of"),
    ("userlaws:NoStep", {}, "controller.law", "does not define step(self, x)"),
    ("userlaws:WrongStep", {}, "controller.law", "wrong signature"),
    ("userlaws:BadConfig", {}, "controller.law", "must be a msgspec.Struct"),
    ("userlaws:PlainTheory", {}, "controller.law", "theory must be a classmethod"),
    ("userlaws:Damper", {"kp": 1.0}, "controller.params.kp", "userlaws:Damper takes: kd, n"),
    ("userlaws:Damper", {"n": "three"}, "controller.params.n", "Expected `int`"),
    ("joint_pd", {"kd": 1.0}, "controller.params.kd", "joint_pd takes none"),
])
def test_a_bad_law_is_refused_on_load_naming_it_and_the_key(
        user_module: str, law: str, params: dict[str, object], key: str, words: str) -> None:
    with pytest.raises(LawError) as e:
        _load(law, **params)
    assert e.value.key == key and e.value.law == law
    assert words in str(e.value) and e.value.file and e.value.file.endswith("III-1.toml")
    assert isinstance(e.value, ConfigError)  # the CLI's exit 2


def test_a_law_that_breaks_its_contract_while_stepping_is_named(user_module: str) -> None:
    from forcerig.controller.runner import LawRunner

    runner = LawRunner(_load(f"{user_module}:NaNAfter"))
    q = np.asarray([0.0, 0.6, 2.6, 0.0, 0.6, 0.0])
    assert np.all(np.isfinite(runner.step(q, np.zeros(6), 4).tau))
    with pytest.raises(LawError, match=r"NaNAfter': step gave a non-finite torque .* state 5"):
        runner.step(q, np.zeros(6), 5)
    with pytest.raises(LawError, match="could not be built: RuntimeError: no gains today"):
        LawRunner(_load(f"{user_module}:Raises"))


def test_the_contract_checks_what_step_returns() -> None:
    class Shapeless(ControlLaw):
        name = "shapeless"

        def step(self, x: LawInput) -> LawOutput:
            return LawOutput(np.zeros(3))

    x = LawInput(0, 0.0, np.zeros(6), np.zeros(6), np.zeros(6), True)
    with pytest.raises(LawError, match="6 joint torques, got"):
        lawbook.checked(Shapeless(None, None), "shapeless", x)  # type: ignore[arg-type]
    with pytest.raises(LawError, match="registered twice"):
        lawbook.register(type("Twin", (Shapeless,), {"name": "joint_pd"}))


def test_a_theory_that_does_not_say_stable_is_named(user_module: str) -> None:
    from forcerig.rig.judging.claims import p_law_theory

    assert p_law_theory(_load(f"{user_module}:Damper"))["theory"].startswith("none given")
    with pytest.raises(LawError, match="'stable': bool"):
        p_law_theory(_load(f"{user_module}:BadTheory"))


def test_a_users_law_is_judged_by_its_measurement_and_its_sweep_keys_are_numbers(
        user_module: str) -> None:
    from forcerig.rig.experiments.sweep import parse_vary
    from forcerig.rig.judging.rows import kinds

    s = _load(f"{user_module}:Damper")
    assert kinds(s)["predict"] == "law_theory" and kinds(s)["measure"] == ["law_measured"]
    assert scenario.is_number_key(s, "controller.params.kd")
    assert parse_vary("controller.params.n=1,2", s).values == (1.0, 2.0)
    with pytest.raises(ConfigError, match="must name a number"):
        parse_vary("controller.params.nope=1,2", s)


# -- the user's package, installed in a venv outside the repository -------------------
BAD_PACKAGE = {
    "pyproject.toml": '''
        [build-system]
        requires = ["setuptools>=61"]
        build-backend = "setuptools.build_meta"

        [project]
        name = "forcerig-bad-laws"
        version = "0.1"

        [project.entry-points."forcerig.laws"]
        nan_after = "bad_laws.nan:NaNAfter"
        breaks_on_import = "bad_laws.broken:Law"
        too_stiff = "bad_laws.stiff:TooStiff"
        ''',
    "bad_laws/__init__.py": "",
    "bad_laws/broken.py": "import no_such_package_here\n",
    "bad_laws/stiff.py": '''
        from forcerig.controller.lawbook import ControlLaw, LawOutput

        class TooStiff(ControlLaw):
            """Damping the light wrist at 2 N m s/rad: too much for a 1 ms sample."""
            name = "too_stiff"

            def step(self, x):
                return LawOutput(self.ctx.model.gravity(x.q) - 2.0 * x.dq)
        ''',
    "bad_laws/nan.py": '''
        import math
        from forcerig.controller.lawbook import ControlLaw, LawOutput

        class NaNAfter(ControlLaw):
            name = "nan_after"

            def step(self, x):
                kv = self.ctx.scen.controller.kv  # the wrist is light: its own damping
                tau = self.ctx.model.gravity(x.q) - [k * v for k, v in zip(kv, x.dq)]
                return LawOutput(tau * math.nan if x.step >= 200 else tau)
        ''',
}


@pytest.fixture(scope="module")
def user_venv(tmp_path_factory: pytest.TempPathFactory,
              venv_borrowing_deps: Callable[..., Path]) -> tuple[Path, Path]:
    """(a venv outside the repository with the example and the bad laws installed, the
    example's copy)."""
    tmp = tmp_path_factory.mktemp("userlaw")
    example = tmp / "forcerig-pi-force"
    shutil.copytree(EXAMPLE, example, ignore=shutil.ignore_patterns(
        "build", "*.egg-info", "__pycache__", "runs"))
    bad = tmp / "bad-laws"
    for rel, text in BAD_PACKAGE.items():
        (bad / rel).parent.mkdir(parents=True, exist_ok=True)
        (bad / rel).write_text(textwrap.dedent(text))
    venv = tmp / "venv"
    # the rig and its dependencies from the test's own environment, the laws from their
    # packages alone
    venv_borrowing_deps(venv, editable=True)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"),
                    "install", "--quiet", "--no-deps", str(example), str(bad)], check=True,
                   timeout=600, cwd=tmp)
    return venv, example


def _forcerig(venv: Path, cwd: Path, *args: str, timeout: float = 600
              ) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run([str(venv / "bin" / "python"), "-m", "forcerig.rig.cli", *args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


@pytest.mark.slow
def test_the_example_law_runs_from_its_package_and_is_judged_by_its_theory(
        user_venv: tuple[Path, Path], tmp_path: Path, no_leftovers: None) -> None:
    venv, example = user_venv
    out = tmp_path / "pi.mcap"
    r = _forcerig(venv, tmp_path, "run", str(example / "pi-force.toml"), "--set",
                  "run.duration=2.5", "--out", str(out), "--no-progress", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["checks"] and {c["verdict"] for c in rep["checks"]} == {"agrees"}
    # the log says which law ran, and analyse judges it again from the log alone: the
    # theory's stable variant holds f_des, its unstable one does not, and both agree
    for variant, stable in (("stable", True), ("direct_too_high", False)):
        a = _forcerig(venv, tmp_path, "analyse", str(out.with_name(f"pi.{variant}.mcap")),
                      "--json")
        assert a.returncode == 0, a.stderr
        res = json.loads(a.stdout)["theory"]
        pred = res["prediction"]
        assert pred["law class"] == "pi_force.law:PIForce" and pred["stable"] is stable
        assert (pred["measured"]["class"] == "converged") is stable
        assert {c["verdict"] for c in res["checks"]} == {"agrees"}


@pytest.mark.slow
def test_a_sweep_varies_the_users_own_parameter(
        user_venv: tuple[Path, Path], tmp_path: Path, no_leftovers: None) -> None:
    venv, example = user_venv
    r = _forcerig(venv, tmp_path, "sweep", str(example / "pi-force.toml"), "--variant",
                  "stable", "--vary", "controller.params.k_p=0.5,1.5", "--set",
                  "run.duration=2.0", "--out", str(tmp_path / "sweep"), "--no-progress",
                  "--json", "--workers", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(r.stdout)
    by_kp = {p["values"]["controller.params.k_p"]: p for p in res["points"]}
    assert by_kp[0.5]["predicted"]["sampled"] is True and by_kp[1.5]["predicted"]["sampled"] \
        is False
    assert by_kp[0.5]["measured"]["stable"] and not by_kp[1.5]["measured"]["stable"]


@pytest.mark.slow
@pytest.mark.parametrize(("law", "words"), [
    ("breaks_on_import", "cannot import bad_laws.broken: ModuleNotFoundError"),
    ("bad_laws.nan:NoSuch", "has no NoSuch"),
])
def test_a_bad_law_of_a_package_is_refused_before_anything_starts(
        user_venv: tuple[Path, Path], tmp_path: Path, no_leftovers: None, law: str,
        words: str) -> None:
    venv, _ = user_venv
    r = _forcerig(venv, tmp_path, "run", "sweep-direct", "--set", f"controller.law={law}",
                  "--out", str(tmp_path / "bad.mcap"), "--no-progress")
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"controller.law: law '{law}': " in r.stderr and words in r.stderr
    assert not (tmp_path / "bad.mcap").exists()  # refused before any process started


@pytest.mark.slow
def test_a_law_that_gives_nan_stops_the_run_with_exit_2_and_its_log_whole(
        user_venv: tuple[Path, Path], tmp_path: Path, no_leftovers: None) -> None:
    venv, _ = user_venv
    out = tmp_path / "nan.mcap"
    r = _forcerig(venv, tmp_path, "run", "III-1", "--set", "controller.law=nan_after",
                  "--set", "run.duration=2.0", "--set", "disturbance.kind=none", "--out",
                  str(out), "--no-progress")
    assert r.returncode == 2, r.stdout + r.stderr
    assert "law 'nan_after': step gave a non-finite torque" in r.stderr
    assert "state 200" in r.stderr and str(out) in r.stderr
    # the log is finished, with what came before the failure and the failure itself (read
    # where the law is installed: judging a log asks its law for its theory)
    a = _forcerig(venv, tmp_path, "analyse", str(out), "--json")
    assert a.returncode == 0, a.stderr
    res = json.loads(a.stdout)
    assert not res["damage"] and "non-finite torque" in res["failure"]
    assert 190 <= res["counts"]["forcerig/controller/command"] <= 201


@pytest.mark.slow
def test_a_users_law_the_plant_stops_as_unstable_is_not_judged_settled(
        user_venv: tuple[Path, Path], tmp_path: Path, no_leftovers: None) -> None:
    venv, _ = user_venv
    r = _forcerig(venv, tmp_path, "run", "III-1", "--set", "controller.law=too_stiff",
                  "--set", "run.duration=1.0", "--out", str(tmp_path / "s.mcap"),
                  "--no-progress", "--json")
    assert r.returncode == 1, r.stdout + r.stderr
    (c,) = json.loads(r.stdout)["checks"]
    assert c["verdict"] == "DISAGREES" and "stopped early by the plant's limits" in c["measured"]
