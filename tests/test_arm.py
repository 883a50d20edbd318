"""Any serial arm from a URDF: the Panda's two models agree, a small arm written here runs
end to end, and every URDF the rig cannot run is refused, naming the file and the reason."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import dartpy as dart
import numpy as np
import pytest

from forcerig.arm import ARMS, load_arm_spec
from forcerig.controller.arm_model import ArmModel
from forcerig.errors import ArmError, ConfigError
from forcerig.plant.model import load_arm
from forcerig.rig import scenario
from forcerig.rig.launch.armcheck import check_arm_models, disagreement
from forcerig.rig.metrics.analysis import read_log

ROOT = Path(__file__).resolve().parents[1]


def _link(name: str, mass: float = 1.0, com: str = "0 0 0.1") -> str:
    return (f'<link name="{name}"><inertial><origin xyz="{com}" rpy="0 0 0"/>'
            f'<mass value="{mass}"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" '
            f'izz="0.005"/></inertial></link>')


def _joint(name: str, parent: str, child: str, *, kind: str = "revolute", xyz: str = "0 0 0.3",
           axis: str = "0 1 0", limit: str = 'lower="-3" upper="3" effort="200" velocity="5"'
           ) -> str:
    lim = f"<limit {limit}/>" if limit else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="0 0 0"/><axis xyz="{axis}"/>{lim}</joint>')


def three_link_urdf(extra: str = "", *, j2: str = "", l3: str = "") -> str:
    """A planar-ish 3-joint arm: a vertical axis, then two pitch joints, 0.3 m links."""
    return textwrap.dedent(f"""\
        <?xml version="1.0"?>
        <robot name="tri">
          {_link("base", 0.5)}
          {_link("l1")}
          {_joint("j1", "base", "l1", xyz="0 0 0.2", axis="0 0 1")}
          {_link("l2")}
          {j2 or _joint("j2", "l1", "l2", xyz="0 0 0.1")}
          {l3 or _link("l3", 0.5)}
          {_joint("j3", "l2", "l3")}
          <link name="flange"/>
          {_joint("jf", "l3", "flange", kind="fixed", limit="")}
          {extra}
        </robot>
        """)


def _write(tmp_path: Path, text: str, name: str = "arm.urdf") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# ---- the Panda ---------------------------------------------------------------------------


def test_the_panda_is_seven_revolute_joints_with_its_fingers_locked():
    spec = load_arm_spec("panda")
    assert spec.n == 7 and spec.joints == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert spec.locked == ("panda_finger_joint1", "panda_finger_joint2")
    assert "locked at 0 beyond the flange: panda_finger_joint1" in spec.describe()
    # Gaz et al.'s identified link 1 (RA-L 2019), as the file carries it
    assert 'name="panda_link1"' in spec.urdf and 'value="4.970684"' in spec.urdf
    assert "package://" not in spec.urdf and "<mesh" not in spec.urdf


def test_the_pandas_pinocchio_model_is_darts_to_1e_9():
    spec = load_arm_spec("panda")
    arm = load_arm(dart.simulation.World(), spec=spec)
    model = ArmModel(spec=spec)
    rng = np.random.default_rng(7)
    flange = arm.skeleton.getBodyNode("panda_link8")
    for _ in range(20):
        q = np.array(spec.lower) + rng.random(7) * (np.array(spec.upper) - spec.lower)
        arm.skeleton.setPositions(q)
        np.testing.assert_allclose(model.mass_matrix(q), arm.skeleton.getMassMatrix(),
                                   atol=1e-9, rtol=0)
        np.testing.assert_allclose(model.gravity(q), arm.skeleton.getGravityForces(),
                                   atol=1e-9, rtol=0)
        np.testing.assert_allclose(model.point_jacobian(q, "flange"),
                                   flange.getWorldJacobian(np.zeros(3)), atol=1e-9, rtol=0)
        # the tip: 0.12 m out along the flange's z
        R, tip = model.tip_pose(q)
        np.testing.assert_allclose(tip, model.point_position(q, "flange") + R[:, 2] * 0.12,
                                   atol=1e-12)


@pytest.mark.parametrize("name", list(ARMS))
def test_the_built_in_arms_are_read_alike_by_dart_and_pinocchio(name: str):
    what, q, d = disagreement(load_arm_spec(name), samples=10)
    assert d < 1e-9, (what, q, d)


# ---- a small arm of the test's own -------------------------------------------------------


def test_a_three_joint_arm_written_here_runs_end_to_end_and_settles_where_3_5_says(tmp_path):
    _write(tmp_path, three_link_urdf())
    scen = tmp_path / "tri.toml"
    scen.write_text(textwrap.dedent("""\
        [run]
        duration = 1.5
        [plant]
        urdf = "arm.urdf"
        flange = "flange"
        q0 = [0.0, 0.3, 0.6]
        dq0 = [0.0, 0.0, 0.0]
        hold_damping = [5.0, 5.0, 5.0]
        [controller]
        law = "joint_pd"
        q_d = [0.0, 0.3, 0.6]
        kp = [50.0, 400.0, 200.0]
        kv = [2.0, 20.0, 5.0]
        [disturbance]
        kind = "constant"
        point = "l3"
        force = [10.0, 0.0, -20.0]
        """), encoding="utf-8")
    out = tmp_path / "tri.mcap"
    p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", str(scen),
                        "--transport", "inproc", "--out", str(out), "--no-progress"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    said = p.stdout + p.stderr
    assert p.returncode == 0, said
    assert "arm tri (arm.urdf): 3 joints, base to flange" in said
    assert "theta_ss (3.5)" in said and "REPRODUCED" in said, said
    log = read_log(out)
    states, cmds = log.get("plant/state"), log.get("controller/command")
    assert len(states) == 1501 and all(len(s["q"]) == 3 and len(s["tau"]) == 3 for s in states)
    assert all(len(c["tau"]) == 3 for c in cmds)
    # the force pushes the arm off its set point: it moved, and settled
    q_end = np.asarray(states[-1]["q"])
    assert np.max(np.abs(q_end - [0.0, 0.3, 0.6])) > 1e-3


# ---- what is refused ---------------------------------------------------------------------


REFUSED = {
    "not_xml": ("<robot><link name='a'>", "not a URDF (XML)"),
    "no_flange_link": (three_link_urdf(), "plant.flange: no link 'hand'"),
    "continuous_joint": (three_link_urdf(j2=_joint("j2", "l1", "l2", kind="continuous",
                                                   limit="")),
                         "joint 'j2' is 'continuous'"),
    "prismatic_in_chain": (three_link_urdf(j2=_joint("j2", "l1", "l2", kind="prismatic")),
                           "joint 'j2' is 'prismatic'"),
    "joint_without_limits": (three_link_urdf(j2=_joint("j2", "l1", "l2", limit="")),
                             "joint 'j2' has no limit 'lower'"),
    "link_without_inertia": (three_link_urdf(l3='<link name="l3"/>'),
                             "link 'l3' (moved by 'j3') has no <inertial>"),
    "a_branch": (three_link_urdf(_link("other") + _joint("jo", "l1", "other")),
                 "joint 'jo' (revolute) is off the chain"),
    "two_roots": (three_link_urdf(_link("island")), "expected one root link, found 2"),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_a_urdf_the_rig_cannot_run_is_refused_naming_the_file_and_why(tmp_path, case: str):
    text, why = REFUSED[case]
    path = _write(tmp_path, text)
    flange = "hand" if case == "no_flange_link" else "flange"
    with pytest.raises(ArmError) as info:
        load_arm_spec(urdf=str(path), flange=flange)
    assert str(path) in str(info.value) and why in str(info.value), str(info.value)


def test_a_missing_file_and_a_missing_flange_key_are_refused(tmp_path):
    with pytest.raises(ArmError, match="no such URDF file"):
        load_arm_spec(urdf=str(tmp_path / "none.urdf"), flange="x")
    path = _write(tmp_path, three_link_urdf())
    with pytest.raises(ArmError, match=r"plant\.flange is not given"):
        load_arm_spec(urdf=str(path))


def test_a_urdf_dart_and_pinocchio_read_differently_is_refused(tmp_path, monkeypatch):
    # the two libraries agree on every valid file tried; the refusal is shown by making
    # Pinocchio's reading differ (its gravity load off by 1e-6 N m)
    spec = load_arm_spec(urdf=str(_write(tmp_path, three_link_urdf())), flange="flange")
    real = ArmModel.gravity
    monkeypatch.setattr(ArmModel, "gravity", lambda self, q: real(self, q) + 1e-6)
    with pytest.raises(ArmError, match=r"DART and Pinocchio read the arm differently: g\(q\)"):
        check_arm_models(spec)
    monkeypatch.setattr(ArmModel, "gravity", real)
    check_arm_models(spec)  # the file itself is read alike


def test_a_scenario_naming_a_bad_urdf_exits_2_naming_both_files(tmp_path):
    _write(tmp_path, three_link_urdf(j2=_joint("j2", "l1", "l2", limit="")))
    scen = tmp_path / "bad.toml"
    scen.write_text('[plant]\nurdf = "arm.urdf"\nflange = "flange"\n', encoding="utf-8")
    p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", str(scen),
                        "--transport", "inproc", "--out", str(tmp_path / "x.mcap")],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stdout + p.stderr
    assert str(scen) in p.stderr and str(tmp_path / "arm.urdf") in p.stderr
    assert "joint 'j2' has no limit 'lower'" in p.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_per_joint_keys_must_have_the_arms_n_naming_the_key_the_arm_and_n():
    with pytest.raises(ConfigError) as info:
        scenario.load("III-1", {"plant.arm": "panda"})
    msg = str(info.value)
    assert info.value.key == "plant.q0"
    assert "the arm panda has n = 7 joints" in msg and "give 7" in msg


def test_the_pumas_points_keep_their_names_and_every_moving_link_is_one():
    spec = load_arm_spec()
    assert {"tip", "flange", "elbow", "wrist"} <= set(spec.points)
    assert {f"link{j}" for j in range(1, 7)} <= set(spec.points)
    assert json.dumps(spec.points["elbow"]) == json.dumps(["link2", [0.4318, 0.0, 0.0]])


# ---- the Panda's scenarios: its demo and its rows of the paper ---------------------------


def _cli(*args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forcerig.rig.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def test_forcerig_paper_arm_panda_lists_and_reproduces_its_rows(tmp_path):
    listed = _cli("paper", "--arm", "panda", "--list", cwd=tmp_path)
    assert listed.returncode == 0, listed.stderr
    rows = [line.split()[0] for line in listed.stdout.split("\n\n")[0].splitlines()[1:]]
    puma = _cli("paper", "--list", cwd=tmp_path).stdout.split("\n\n")[0].splitlines()[1:]
    assert rows == [line.split()[0] for line in puma], listed.stdout  # every row applies
    # four of them, a law of each kind: joint PD, hybrid at the Panda's elbow, joint PD
    # against a spring surface, direct force feedback (the whole paper: the note's figures)
    only = [w for r in ("III-1", "III-5", "V-1", "V-5") for w in ("--only", r)]
    p = _cli("paper", "--arm", "panda", "--transport", "inproc", "--no-progress", "--out",
             str(tmp_path / "paper"), *only, cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    assert "4 of 4 rows agree" in p.stdout, p.stdout
    assert (tmp_path / "paper" / "report.md").is_file()


def test_forcerig_demo_arm_panda_in_lockstep_gives_the_papers_verdicts(tmp_path):
    # the realtime demo's three runs with a one-sample delay injected, deterministic
    p = _cli("demo", "--arm", "panda", "--clock", "lockstep", "--transport", "inproc",
             "--link", "command.delay=1ms", "--no-progress", "--out", str(tmp_path / "d"),
             cwd=tmp_path)
    said = p.stdout + p.stderr
    assert p.returncode == 0, said[-4000:]
    assert "arm panda (panda.urdf): 7 joints" in said
    assert said.count("[rig] arm panda") == 1  # said once, not once a run
    assert "verdict: the paper's claims REPRODUCED" in p.stdout, p.stdout
    assert (tmp_path / "d" / "demo-force.png").is_file()


def test_demo_arm_refuses_a_file_of_ones_own(tmp_path):
    p = _cli("demo", str(ROOT / "scenarios" / "demo.toml"), "--arm", "panda", cwd=tmp_path)
    assert p.returncode == 2 and "--arm panda runs that arm's scenarios by name" in p.stderr


# ---- the PUMA: what it recorded before any arm came from a URDF, bit for bit ------------


def test_the_puma_records_bit_for_bit_what_it_did_before_arms_came_from_urdfs(tmp_path):
    # tests/data/puma-lockstep.json: the fingerprints of these runs on the rig of the
    # commit before (a4e75b7), made with the same command; one row of every paper law
    want = json.loads((ROOT / "tests" / "data" / "puma-lockstep.json").read_text())["runs"]
    rows = sorted({name.split(".")[0] for name in want})
    out = tmp_path / "now.json"
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "lockstep_hash.py"),
                        "--transport", "inproc", "--set", "run.duration=0.8",
                        "--out", str(out), *rows], cwd=ROOT, capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stdout + p.stderr
    got = {k: v["topics"] for k, v in json.loads(out.read_text()).items()}
    assert sorted(got) == sorted(want)
    differ = {run: [t for t in want[run] if got[run].get(t) != want[run][t]] for run in want}
    assert not any(differ.values()), differ


def test_plant_tool_length_moves_the_tip_in_the_plant_and_the_controllers_model():
    from forcerig.robot import DEFAULT_TOOL, cylinder_tool

    assert cylinder_tool(1.0) == DEFAULT_TOOL  # the default is the URDF's tool, exactly
    spec = load_arm_spec("panda")
    tool = cylinder_tool(1.5, 0.2)
    arm = load_arm(dart.simulation.World(), tool, spec)
    model = ArmModel(tool=tool, spec=spec)
    q = np.array([0.1, -0.5, 0.2, -2.0, 0.1, 1.6, 0.3])
    arm.skeleton.setPositions(q)
    body, off = arm.point("tip")
    R, tip = model.tip_pose(q)
    np.testing.assert_allclose(tip, body.getWorldTransform().multiply(off), atol=1e-12)
    np.testing.assert_allclose(tip, model.point_position(q, "flange") + 0.2 * R[:, 2],
                               atol=1e-12)
    np.testing.assert_allclose(model.mass_matrix(q), arm.skeleton.getMassMatrix(), atol=1e-9)
    with pytest.raises(ConfigError, match="tool_length"):
        scenario.load("III-1", {"plant.tool_length": 0.0})


def test_meshes_behind_package_uris_need_not_be_found(tmp_path):
    # as example-robot-data's panda.urdf has them: the rig draws and simulates no link
    # geometry, so a mesh no one can resolve is left out, not an error
    mesh = ('<visual><geometry><mesh filename="package://nowhere/meshes/l2.dae"/></geometry>'
            '</visual><collision><geometry><mesh filename="package://nowhere/meshes/l2.stl"/>'
            '</geometry></collision>')
    text = three_link_urdf().replace('<link name="l2">', f'<link name="l2">{mesh}')
    assert "package://nowhere" in text
    spec = load_arm_spec(urdf=str(_write(tmp_path, text)), flange="flange")
    assert "package://" not in spec.urdf and "<mesh" not in spec.urdf
    check_arm_models(spec)  # DART and Pinocchio load it, and read it alike
    arm = load_arm(dart.simulation.World(), spec=spec)
    colliding = [b.getName() for b in arm.skeleton.getBodyNodes()
                 for sn in b.getShapeNodes() if sn.hasCollisionAspect()]
    assert colliding == ["tool"]
