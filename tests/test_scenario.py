"""Scenario loading and validation (``rig.scenario``) and the ``forcerig`` command line.

Every shipped scenario and variant must build; every kind of bad input must be refused
with a ConfigError naming the file, the key and what is allowed, before anything runs.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
import typing
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import pytest

from forcerig.bus.config import (
    NONNEGATIVE,
    POSITIVE,
    Config,
    Gains3,
    MayBeInfinite,
    from_table,
    vec,
)
from forcerig.errors import ConfigError
from forcerig.plant.config import PlantCfg
from forcerig.rig import scenario as sm

SCENARIO_FILES = sorted(sm.SCENARIO_DIR.glob("*.toml"))


def test_there_are_scenarios_to_check():
    assert sm.SCENARIO_DIR == Path(__file__).resolve().parent.parent / "scenarios"
    assert len(SCENARIO_FILES) >= 5


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=[p.stem for p in SCENARIO_FILES])
def test_every_scenario_file_loads_and_each_variant_builds(path):
    scen = sm.load(str(path))
    assert scen.source == str(path)
    assert scen.run.id == path.stem  # each file is one row of the claims table
    by_name = sm.load(path.stem)
    assert by_name == msgspec.structs.replace(scen, source=by_name.source)
    for name, overrides in scen.variants.items():
        v = sm.variant(scen, name)
        assert v.variants == {}
        for dotted, value in overrides.items():
            section, key = dotted.split(".")
            got = getattr(getattr(v, section), key)
            assert got == (float(value) if isinstance(value, int) and isinstance(got, float)
                           else value)


def test_unknown_variant_name_is_refused():
    scen = sm.load("III-3")
    with pytest.raises(ConfigError, match="kp_x1"):
        sm.variant(scen, "kp_x9")


# ---- errors name the file, the key and the rule ----------------------------------------


def _write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _load_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        sm.load(str(path))
    return info.value


BAD_CASES = {
    "unknown_key": (
        "[controller]\nkpp = [1, 2, 3, 4, 5, 6]\n",
        "controller.kpp",
        ["allowed", "kp_scale", "kv1"],
    ),
    "unknown_section": (
        "[contoller]\nlaw = 'joint_pd'\n",
        "contoller",
        ["allowed", "controller", "sensor", "variants"],
    ),
    "wrong_type_number": (
        "[run]\nduration = 'long'\n",
        "run.duration",
        ["got 'long'", "allowed: a finite number in (0, 86400]"],
    ),
    "wrong_type_bool_for_number": (
        "[run]\ndt = true\n",
        "run.dt",
        ["got True", "allowed: a finite number > 0"],
    ),
    "wrong_type_int": (
        "[run]\nseed = 1.5\n",
        "run.seed",
        ["got 1.5", "allowed: an integer"],
    ),
    "wrong_type_bool": (
        "[sensor]\ntare_at_start = 1\n",
        "sensor.tare_at_start",
        ["got 1", "allowed: true or false"],
    ),
    "wrong_type_list_item": (
        "[controller]\nkp = [1, 2, 'x', 4, 5, 6]\n",
        "controller.kp[2]",
        ["got 'x'", "allowed: a finite number >= 0"],
    ),
    "not_a_table": (
        "run = 3\n",
        "run",
        ["expected a table"],
    ),
    "bad_choice_law": (
        "[controller]\nlaw = 'foo'\n",
        "controller.law",
        ["'foo'", "joint_pd", "task_pd", "hybrid"],
    ),
    "bad_choice_env": (
        "[environment]\nkind = 'trampoline'\n",
        "environment.kind",
        ["free", "wall", "msd"],
    ),
    "bad_choice_point": (
        "[disturbance]\npoint = 'knee'\n",
        "disturbance.point",
        ["tip", "elbow", "wrist", "flange"],
    ),
    "wrong_length_per_joint": (  # one value per joint: the arm's n, named with the arm
        "[controller]\nkp = [1, 2, 3, 4, 5]\n",
        "controller.kp",
        ["got 5 values", "the arm puma560 has n = 6 joints", "give 6"],
    ),
    "wrong_length_vec6": (
        "[controller]\nkp_task = [1, 2, 3, 4, 5]\n",
        "controller.kp_task",
        ["got 5 values", "allowed: 6 finite numbers, each >= 0"],
    ),
    "negative_per_joint_gain": (
        "[controller]\nkv = [1, 2, 3, 4, 5, -6]\n",
        "controller.kv[5]",
        [">= 0"],
    ),
    "unknown_arm": (
        "[plant]\narm = \"kuka\"\n",
        "plant.arm",
        ["unknown arm 'kuka'", "allowed: puma560, panda"],
    ),
    "point_not_of_the_arm": (
        "[disturbance]\npoint = \"knee\"\n",
        "disturbance.point",
        ["'knee' is not a point of the arm puma560", "allowed: tip, flange, link1"],
    ),
    "wrong_length_vec3": (
        "[disturbance]\nforce = [1, 2, 3, 4]\n",
        "disturbance.force",
        ["got 4 values", "allowed: 3 finite numbers"],
    ),
    "negative_gain": (
        "[controller]\nkv = [40, 40, 15, 0.6, -0.5, 0.15]\n",
        "controller.kv[4]",
        ["got -0.5", ">= 0"],
    ),
    "negative_kp1": (
        "[controller]\nkp1 = [-1, 0, 0]\n",
        "controller.kp1[0]",
        [">= 0"],
    ),
    "non_positive_duration": (
        "[run]\nduration = 0\n",
        "run.duration",
        ["got 0", "(0, 86400]"],
    ),
    "negative_stiffness": (
        "[environment]\nk_e = -10.0\n",
        "environment.k_e",
        [">= 0"],
    ),
    "non_finite_scalar": (
        "[environment]\nk_e = inf\n",
        "environment.k_e",
        ["finite"],
    ),
    "sensor_rate_not_a_divisor": (
        "[sensor]\nrate_hz = 300.0\n",
        "sensor.rate_hz",
        ["divide", "1000 Hz", "300"],
    ),
    "sensor_rate_above_plant_rate": (
        "[sensor]\nrate_hz = 2000.0\n",
        "sensor.rate_hz",
        ["divide", "1000 Hz"],
    ),
    "zero_normal": (
        "[environment]\nkind = 'wall'\nnormal = [0, 0, 0]\n",
        "environment.normal",
        ["non-zero"],
    ),
    "bad_variant_value": (
        "[variants.v1]\n\"controller.law\" = 'foo'\n",
        "controller.law",
        ["joint_pd", "task_pd", "hybrid"],
    ),
    "bad_variant_key": (
        "[variants.v1]\n\"nosuch.kp\" = 1\n",
        "nosuch.kp",
        ["SECTION.KEY", "controller"],
    ),
    "bad_variant_table": (
        "variants = { v1 = 3 }\n",
        "variants.v1",
        ["SECTION.KEY"],
    ),
    "not_toml": (
        "[run\nduration = 1\n",
        None,
        ["not valid TOML"],
    ),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_scenario_is_refused_naming_file_key_and_rule(tmp_path, case):
    text, key, fragments = BAD_CASES[case]
    path = _write(tmp_path, text, f"{case}.toml")
    err = _load_error(path)
    msg = str(err)
    assert str(path) in msg and err.file == str(path)
    if key is not None:
        assert err.key == key
        assert key in msg
    for frag in fragments:
        assert frag in msg, (frag, msg)


def test_sensor_rate_that_divides_the_plant_rate_is_accepted(tmp_path):
    scen = sm.load(str(_write(tmp_path, "[sensor]\nrate_hz = 250.0\n")))
    assert scen.sensor.rate_hz == 250.0


def test_good_variants_of_a_file_with_one_bad_variant_are_refused_as_a_whole(tmp_path):
    text = ("[variants.ok]\n\"controller.kp_scale\" = 2.0\n"
            "[variants.bad]\n\"controller.kp_scale\" = -1.0\n")
    err = _load_error(_write(tmp_path, text))
    assert err.key == "controller.kp_scale" and "> 0" in str(err)


@pytest.mark.parametrize("line", ["[controller]\nkp = [nan, 400, 200, 20, 20, 10]",
                                  "[plant]\nq0 = [inf, 0.6, 2.6, 0, 0.6, 0]",
                                  "[sensor]\nbias = [0, 0, 0, 0, 0, nan]"],
                         ids=["kp_nan", "q0_inf", "bias_nan"])
def test_non_finite_vector_entries_are_refused(tmp_path, line):
    err = _load_error(_write(tmp_path, line + "\n"))
    assert "finite" in str(err)


@pytest.mark.parametrize("settle", [0.0, -0.1, 1.5])
def test_settle_outside_zero_one_is_refused(tmp_path, settle):
    err = _load_error(_write(tmp_path, f"[run]\nsettle = {settle}\n"))
    assert err.key == "run.settle"


# ---- overrides, parse_value, JSON ------------------------------------------------------


def test_set_overrides_take_effect():
    base = sm.load("III-1")
    over = sm.load("III-1", {"controller.kp_scale": 2.0, "sensor.noise_force": 0.0,
                            "controller.kp": [1, 2, 3, 4, 5, 6]})
    assert base.controller.kp_scale == 1.0 and over.controller.kp_scale == 2.0
    assert over.sensor.noise_force == 0.0 != base.sensor.noise_force
    assert over.controller.kp == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    # what the file sets and the override does not touch stays
    assert over.disturbance == base.disturbance


def test_bad_set_overrides_are_refused_naming_the_key():
    with pytest.raises(ConfigError) as info:
        sm.load("III-1", {"controller.nope": 1})
    assert info.value.key == "controller.nope" and "III-1.toml" in str(info.value)
    with pytest.raises(ConfigError) as info:
        sm.load("III-1", {"kp_scale": 2.0})
    assert "--set" in str(info.value) and "SECTION.KEY" in str(info.value)
    with pytest.raises(ConfigError) as info:
        sm.load("III-1", {"controller.kp_scale": -2.0})
    assert info.value.key == "controller.kp_scale" and "> 0" in str(info.value)


def test_unknown_scenario_name_lists_the_known_ones():
    with pytest.raises(ConfigError) as info:
        sm.load("no-such-scenario")
    assert "III-1" in str(info.value) and "no-such-scenario" in str(info.value)


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("2.5", 2.5),
        ("3", 3),
        ("-4", -4),
        ("1e3", 1000.0),
        ("[1, 2.5, -3]", [1, 2.5, -3]),
        ("[]", []),
        ("true", True),
        ("false", False),
        ('"quoted"', "quoted"),
        ("joint_pd", "joint_pd"),
        ("hello world", "hello world"),
        ("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7447"),
    ],
)
def test_parse_value(text, value):
    got = sm.parse_value(text)
    assert got == value and type(got) is type(value)


def test_parse_value_inf():
    assert sm.parse_value("inf") == math.inf


def _custom() -> sm.Scenario:
    return sm.from_dict({
        "run": {"id": "T", "duration": 0.5, "seed": 7, "clock": "realtime"},
        "environment": {"kind": "msd", "k_e": 1234.5, "normal": [0, 0, 1]},
        "disturbance": {"kind": "pulse", "force": [1, 2, 3], "t_on": 0.1, "t_off": 0.3},
        "controller": {"law": "hybrid", "kp1": [10, 20, 30], "point": "wrist"},
        "sensor": {"rate_hz": 500.0, "tare_at_start": True},
        "variants": {"a": {"controller.kp_scale": 2.0}},
    })


def test_json_round_trip_is_equal():
    s = _custom()
    back = sm.from_json(s.to_json())
    assert back == s
    assert back.variants == {"a": {"controller.kp_scale": 2.0}}
    default = sm.from_dict({})
    assert math.isinf(default.disturbance.t_off)  # inf survives JSON
    assert sm.from_json(default.to_json()) == default


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=[p.stem for p in SCENARIO_FILES])
def test_json_round_trip_of_shipped_scenarios_keeps_every_section(path):
    s = sm.load(str(path))
    back = sm.from_json(s.to_json())
    # the source file name travels with the scenario to the child processes
    assert back == s


def test_n_steps_and_to_dict():
    s = _custom()
    assert s.n_steps == 500
    d = s.to_dict()
    assert d["controller"]["kp1"] == [10.0, 20.0, 30.0]
    assert d["environment"]["kind"] == "msd"


# ---- the command line ----------------------------------------------------------------


def _forcerig(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forcerig.rig.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=30)


def test_cli_bad_set_key_exits_2_before_starting_anything(tmp_path):
    out = tmp_path / "out" / "x.mcap"
    t0 = time.monotonic()
    r = _forcerig(["run", "III-1", "--set", "controller.nope=1", "--out", str(out),
                   "--no-progress"], tmp_path)
    elapsed = time.monotonic() - t0
    assert r.returncode == 2, r.stderr
    assert "controller.nope" in r.stderr
    assert "III-1.toml" in r.stderr
    assert "allowed" in r.stderr
    assert elapsed < 10.0
    assert not out.exists() and not out.parent.exists()
    assert list(tmp_path.iterdir()) == []  # no runs/ in the working directory either


def test_cli_set_without_equals_exits_2(tmp_path):
    r = _forcerig(["run", "III-1", "--set", "controller.kp_scale", "--out",
                   str(tmp_path / "x.mcap")], tmp_path)
    assert r.returncode == 2
    assert "SECTION.KEY=VALUE" in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_cli_help_lists_subcommands(tmp_path):
    script = Path(sys.executable).with_name("forcerig")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "forcerig.rig.cli"]
    r = subprocess.run([*cmd, "--help"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0
    for sub in ("run", "predict", "analyse", "node", "demo", "sweep", "paper"):
        assert sub in r.stdout
    r = subprocess.run([*cmd, "run", "--help"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0
    for opt in ("--set", "--out", "--clock", "--can", "--external", "--port", "scenario",
                "--link"):
        assert opt in r.stdout


# ---- link impairments in scenarios and on the command line ---------------------------


def test_link_tables_in_a_scenario_file(tmp_path):
    text = ('[link.command]\ndelay = "2ms"\njitter = "0.5ms:normal"\n'
            '[link.can]\nburst = [0.01, 0.3]\nloss = 0.001\n')
    scen = sm.load(str(_write(tmp_path, text)))
    imps = scen.link.impairments
    assert imps["command"].delay == pytest.approx(2e-3)
    assert imps["command"].jitter == pytest.approx(5e-4)
    assert imps["command"].jitter_dist == "normal"
    assert (imps["can"].ge_p, imps["can"].ge_r, imps["can"].loss) == (0.01, 0.3, 0.001)
    assert imps["state"].is_identity and imps["truth"].is_identity
    assert sm.link_steps(scen) == {"state": 0, "truth": 0, "can": 0, "command": 2}
    assert sm.loop_delay_steps(scen) == 1 + 2
    assert sm.tracker_delay_steps(scen) == 1 + 2
    again = sm.from_json(scen.to_json())  # what the nodes and the MCAP metadata get
    assert again.link.impairments == imps


@pytest.mark.parametrize("text, key, fragments", [
    ('[link.command]\ndelay = -0.001\n', "link.command.delay", [">= 0"]),
    ('[link.state]\nloss = 1.5\n', "link.state.loss", ["[0, 1]"]),
    ('[link.can]\njitter = "1ms:gauss"\n', "link.can.jitter", ["uniform, normal, pareto"]),
    ('[link.command]\nlag = "1ms"\n', "link.command.lag", ["allowed", "delay", "jitter"]),
    ('[link.wire]\ndelay = "1ms"\n', "link.wire", ["allowed"]),
], ids=["negative_delay", "loss_over_1", "unknown_dist", "unknown_field", "unknown_link"])
def test_bad_link_tables_are_refused_with_the_allowed_values(tmp_path, text, key, fragments):
    path = _write(tmp_path, text)
    err = _load_error(path)
    assert err.key == key and str(path) in str(err), str(err)
    for frag in fragments:
        assert frag in str(err), (frag, str(err))


def test_link_overrides_win_and_keep_the_files_other_fields(tmp_path):
    path = _write(tmp_path, '[link.command]\ndelay = "2ms"\nloss = 0.1\n')
    scen = sm.load(str(path), {"link.command.delay": 0.004})
    imp = scen.link.impairments["command"]
    assert imp.delay == pytest.approx(4e-3) and imp.loss == 0.1


def test_cli_link_arguments_become_link_overrides():
    from forcerig.rig.cli.options import link_overrides

    over = link_overrides(["command.delay=2ms", "command.jitter=0.5ms:normal",
                            "can.burst=0.01:0.3", "state.loss=1%"])
    assert over == {"link.command.delay": pytest.approx(0.002),
                    "link.command.jitter": pytest.approx(0.0005),
                    "link.command.jitter_dist": "normal", "link.can.ge_p": 0.01,
                    "link.can.ge_r": 0.3, "link.state.loss": pytest.approx(0.01)}
    scen = sm.load("V-5", over)
    assert scen.link.impairments["command"].jitter_dist == "normal"


@pytest.mark.parametrize("arg, fragments", [
    ("wire.delay=1ms", ["unknown link", "state, truth, can, command"]),
    ("command.delay=-1ms", [">= 0"]),
    ("command.loss=2", ["[0, 1]"]),
    ("command.jitter=1ms:gauss", ["uniform, normal, pareto"]),
    ("command.delay", ["LINK.FIELD=VALUE"]),
])
def test_cli_bad_link_argument_exits_2_naming_what_is_allowed(tmp_path, arg, fragments):
    r = _forcerig(["run", "V-5", "--link", arg, "--out", str(tmp_path / "x.mcap"),
                   "--no-progress"], tmp_path)
    assert r.returncode == 2, r.stderr
    for frag in fragments:
        assert frag in r.stderr, (frag, r.stderr)
    assert list(tmp_path.iterdir()) == []


def test_sweep_axes_parse_with_units_and_refuse_bad_keys():
    from forcerig.rig.experiments.sweep import parse_vary

    base = sm.load("sweep-direct")
    a = parse_vary("link.command.delay=0:5ms:6", base)
    assert a.values == pytest.approx((0, 1e-3, 2e-3, 3e-3, 4e-3, 5e-3)) and a.unit == "ms"
    assert a.shown(a.values[2]) == pytest.approx(2.0)
    k = parse_vary("controller.k_f=0.2:3:12", base)
    assert len(k.values) == 12 and k.values[0] == 0.2 and k.values[-1] == 3.0
    g = parse_vary("controller.k_f=1:100:3:log", base)
    assert g.values == pytest.approx((1, 10, 100))
    assert parse_vary("controller.k_f=0.5,1.5", base).values == (0.5, 1.5)
    for bad, frag in [("controller.law=1:2:3", "number"), ("controller.k_f=1:2", "LO:HI:N"),
                      ("controller.k_f=2:1:3", "HI >= LO"), ("controller.k_f=-1:1:3", ">= 0"),
                      ("link.command.delay=-1ms:1ms:3", ">= 0"), ("controller.k_f", "KEY=")]:
        with pytest.raises(ConfigError) as info:
            parse_vary(bad, base)
        assert frag in str(info.value), (bad, str(info.value))


def test_a_kept_point_is_used_only_for_its_own_scenario_run_and_log(tmp_path: Path) -> None:
    from forcerig.rig.experiments import sweep

    s = sm.load("sweep-direct")
    want = sweep.digest(s)
    assert want == sweep.digest(sm.load("sweep-direct"))  # a digest of what it is
    assert want != sweep.digest(sm.with_overrides(s, {"controller.k_f": 0.7}, "test"))
    log = tmp_path / "p.mcap"
    log.write_bytes(b"x")
    kept = tmp_path / "0_0.json"
    measured = {"ok": True, "stable": True, "label": "converged", "log": str(log)}
    sweep._keep(kept, want, measured)
    assert sweep._kept(kept, want) == measured
    assert not list(tmp_path.glob("*.part"))  # written aside, then renamed
    assert sweep._kept(kept, "another scenario") is None
    log.unlink()
    assert sweep._kept(kept, want) is None  # its log is gone: run it again
    log.write_bytes(b"x")
    sweep._keep(kept, want, {"ok": False, "error": "boom", "log": str(log)})
    assert sweep._kept(kept, want) is None  # a failed run is run again
    kept.write_text('{"config": "')  # cut short
    assert sweep._kept(kept, want) is None
    assert sweep._kept(tmp_path / "none.json", want) is None


def test_a_cubes_scores_split_by_slice_and_by_distance_to_the_boundary() -> None:
    from forcerig.rig.experiments.sweep import Axis, Sweep

    axes = [Axis("controller.k_f", (1.0, 2.0)), Axis("controller.f_des", (5.0,)),
            Axis("environment.k_e", (1e4, 1e5))]
    stable = {(0, 0, 0): True, (1, 0, 0): True, (0, 0, 1): True, (1, 0, 1): False}
    measured = {(0, 0, 0): True, (1, 0, 0): True, (0, 0, 1): False, (1, 0, 1): False}
    sw = Sweep(sm.load("sweep-integral"), axes, [
        {"index": list(i), "values": {}, "name": "_".join(map(str, i)),
         "predicted": {"sampled": stable[i], "continuous": True},
         "measured": {"ok": True, "stable": measured[i]}} for i in stable])
    acc = sw.accuracy()
    # (1,0,1) differs from its neighbours (0,0,1) and (1,0,0): those three are near
    assert acc["sampled"]["right"] == 3 and acc["sampled"]["of"] == 4
    assert (acc["sampled_away"]["right"], acc["sampled_away"]["of"]) == (1, 1)
    assert (acc["sampled_near"]["right"], acc["sampled_near"]["of"]) == (2, 3)
    (f0, p0), (f1, p1) = sw.slices()
    assert f0 == {"environment.k_e": 1e4} and f1 == {"environment.k_e": 1e5}
    assert [p["name"] for p in p0] == ["0_0_0", "1_0_0"]
    assert sw.accuracy(p1)["sampled"]["right"] == 1
    assert sw.accuracy(p0)["sampled_near"]["of"] == 1  # a neighbour in the next slice


class _Section(Config, frozen=True):
    """A section of a subsystem's own, as plant/config.py declares them."""

    gain: Annotated[float, POSITIVE] = 1.0
    mode: Literal["a", "b"] = "a"
    gains: Gains3 = vec(0.0, 0.0, 0.0)
    end: Annotated[float, MayBeInfinite()] = math.inf
    count: Annotated[int, NONNEGATIVE] = 0


def test_a_constraint_declared_on_a_field_is_enforced_by_the_loader() -> None:
    # the loader knows no key of this section: what it refuses comes from the annotations
    ok = from_table(_Section, {"gain": 2, "mode": "b", "gains": [1, 2, 3],
                                           "end": math.inf}, "x.toml", "mine")
    assert ok == _Section(gain=2.0, mode="b", gains=[1.0, 2.0, 3.0], end=math.inf)
    assert isinstance(ok.gain, float) and all(isinstance(g, float) for g in ok.gains)
    for table, key, words in [
            ({"gain": 0.0}, "mine.gain", "got 0.0; allowed: a finite number > 0"),
            ({"gain": True}, "mine.gain", "got True; allowed: a finite number > 0"),
            ({"gain": math.inf}, "mine.gain", "allowed: a finite number > 0"),
            ({"mode": "c"}, "mine.mode", "got 'c'; allowed: one of a, b"),
            ({"gains": [1, 2]}, "mine.gains",
             "got 2 values [1, 2]; allowed: 3 finite numbers, each >= 0"),
            ({"gains": [1, -2, 3]}, "mine.gains[1]", "got -2; allowed: a finite number >= 0"),
            ({"gains": [1, "x", 3]}, "mine.gains[1]", "got 'x'; allowed: a finite number >= 0"),
            ({"gains": [1, math.nan, 3]}, "mine.gains[1]", "got nan; allowed: a finite number"),
            ({"end": math.nan}, "mine.end", "got nan; allowed: a number, or inf"),
            ({"count": 1.5}, "mine.count", "got 1.5; allowed: an integer >= 0"),
            ({"count": -1}, "mine.count", "allowed: an integer >= 0"),
            ({"other": 1}, "mine.other", "allowed in [mine]: gain, mode, gains, end, count")]:
        with pytest.raises(ConfigError) as e:
            from_table(_Section, table, "x.toml", "mine")
        assert e.value.key == key and words in str(e.value) and "x.toml" in str(e.value)


def test_every_range_of_the_scenario_is_declared_on_its_subsystem_field() -> None:
    # the scenario module keeps no table of keys and limits of its own
    src = Path(sm.__file__).read_text()
    for gone in ("POSITIVE = {", "NONNEGATIVE = {", "CHOICES", "_SIZES", "str(raw)"):
        assert gone not in src
    hints = typing.get_type_hints(PlantCfg, include_extras=True)
    assert POSITIVE in hints["watchdog"].__metadata__


def test_every_section_is_a_typed_struct_that_refuses_unknown_keys_by_itself() -> None:
    # msgspec, not a loader of ours, checks each section: types, ranges, unknown keys
    for name, cls in sm.SECTIONS.items():
        assert issubclass(cls, Config) and issubclass(cls, msgspec.Struct), name
        with pytest.raises(msgspec.ValidationError, match="unknown field `nope`"):
            msgspec.convert({"nope": 1}, cls)
    with pytest.raises(msgspec.ValidationError, match="> 0"):
        msgspec.convert({"duration": -1.0}, sm.SECTIONS["run"])
