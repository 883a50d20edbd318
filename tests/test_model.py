"""The PUMA 560 in two independent forms must agree, and each must obey physics.

``controller.arm_model.ArmModel`` (pure numpy, from the DH table) and the DART skeleton
loaded by ``plant.model.load_arm`` (from the generated URDF) are compared for M(q), g(q),
Jacobians, point positions and the wrist-sensor wrench.  ArmModel is also checked
against physics without DART: g = dV/dq by finite differences of the potential energy,
M from the kinetic energy of finite-difference link velocities.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from forcerig.arm import load_arm_spec
from forcerig.controller.arm_model import ArmModel
from forcerig.errors import ModelError
from forcerig.plant.make_urdf import URDF_PATH, build_urdf
from forcerig.plant.model import load_arm, true_wrench_at_sensor
from forcerig.robot import (
    DEFAULT_TOOL,
    GRAVITY,
    NAMED_POINTS,
    PUMA560,
    QN,
    QR,
    QS,
    QZ,
    DHLink,
    Tool,
)

NO_TOOL = Tool(mass=0.0, inertia=np.zeros((3, 3)))
ODD_TOOL = Tool(
    mass=2.5,
    com=(0.01, -0.02, 0.08),
    inertia=[[0.004, 0.0003, -0.0002], [0.0003, 0.005, 0.0001], [-0.0002, 0.0001, 0.002]],
    sensor_offset=(0.0, 0.0, 0.03),
    tip=(0.01, 0.0, 0.2),
)
TOOLS = {"default": DEFAULT_TOOL, "none": NO_TOOL, "odd": ODD_TOOL}

_rng = np.random.default_rng(20240611)
CONFIGS = [QZ, QN, QR, QS, *(_rng.uniform(-math.pi, math.pi, size=(4, 6)))]
CONFIG_IDS = ["qz", "qn", "qr", "qs", "rand0", "rand1", "rand2", "rand3"]


@pytest.fixture(scope="module", params=list(TOOLS), ids=list(TOOLS))
def pair(request):
    tool = TOOLS[request.param]
    return tool, ArmModel(tool=tool), load_arm(tool=tool)


def _set_q(arm, q):
    arm.skeleton.setPositions(np.asarray(q, dtype=float))
    arm.skeleton.setVelocities(np.zeros(6))


# ---- Pinocchio's model vs the DH table (the oracle) -----------------------------------


def _dh_model():
    """tests/dh_model.py, loaded by path (the tests are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("dh_model", Path(__file__).with_name(
        "dh_model.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.DHModel


@pytest.mark.parametrize("tool", [*TOOLS.values(), None], ids=[*TOOLS, "no-tool"])
def test_pinocchio_model_matches_the_dh_table(tool):
    """The controller's model (Pinocchio, from the URDF) against the DH table evaluated
    directly (tests/dh_model.py): every quantity a law or a theory reads, to 1e-9."""
    pin_model, dh = ArmModel(tool=tool), _dh_model()(tool=tool)
    rng = np.random.default_rng(7)
    for q in [*CONFIGS, *rng.uniform(-math.pi, math.pi, size=(20, 6))]:
        assert np.abs(pin_model.gravity(q) - dh.gravity(q)).max() < 1e-9
        assert np.abs(pin_model.mass_matrix(q) - dh.mass_matrix(q)).max() < 1e-9
        for name in NAMED_POINTS:
            assert np.abs(pin_model.point_position(q, name) - dh.point_position(q, name)
                          ).max() < 1e-9
            assert np.abs(pin_model.point_jacobian(q, name) - dh.point_jacobian(q, name)
                          ).max() < 1e-9
        for a, b in zip(pin_model.tip_pose(q), dh.tip_pose(q), strict=True):
            assert np.abs(a - b).max() < 1e-9
        for a, b in zip(pin_model.link_transforms(q), dh.link_transforms(q), strict=True):
            assert np.abs(a - b).max() < 1e-9
        for j in range(7):
            assert np.abs(pin_model.link_rotation(q, j) - dh.link_rotation(q, j)).max() < 1e-9


def test_pinocchio_model_refuses_a_stale_urdf(tmp_path, monkeypatch):
    """A URDF whose link 6 is not the table's is refused, naming the file."""
    import forcerig.controller.arm_model as arm_model

    bad = tmp_path / "puma560.urdf"
    odd = Tool(mass=1.0, com=(0.0, 0.0, 0.09))
    bad.write_text(build_urdf(tool=odd))  # a file generated with another default tool
    monkeypatch.setattr(arm_model, "urdf_path", lambda: bad)
    with pytest.raises(ModelError, match=r"puma560\.urdf"):
        ArmModel()


def test_one_pass_serves_a_step():
    """The queries of a control step at one q cost one forward pass; a new q a new one."""
    model = ArmModel()
    model.update(QN)
    _R, x = model.tip_pose(QN)
    key = model._key
    model.point_jacobian(QN, "tip")
    model.gravity(QN)
    assert model._key is key
    model.gravity(QR)
    assert model._key != key
    assert np.allclose(model.tip_pose(QN)[1], x)


# ---- DART vs ArmModel ----------------------------------------------------------------


def test_mass_matrix_and_gravity_agree_with_dart(pair):
    _tool, model, arm = pair
    worst_m = worst_g = 0.0
    for q in CONFIGS:
        _set_q(arm, q)
        dm = np.abs(arm.skeleton.getMassMatrix() - model.mass_matrix(q)).max()
        dg = np.abs(arm.skeleton.getGravityForces() - model.gravity(q)).max()
        worst_m, worst_g = max(worst_m, dm), max(worst_g, dg)
    assert worst_m < 1e-6
    assert worst_g < 1e-6


def test_arm_alone_is_the_published_set():
    """Without a tool, gravload(qs) is the toolbox's documented value."""
    model = ArmModel(tool=NO_TOOL)
    assert np.allclose(model.gravity(QS), [0, 46.0069, 8.7722, 0, 0.0283, 0], atol=1e-4)
    assert np.allclose(ArmModel(tool=None).mass_matrix(QN), model.mass_matrix(QN), atol=1e-15)


@pytest.mark.parametrize("name", list(NAMED_POINTS))
def test_point_positions_and_jacobians_agree_with_dart(pair, name):
    _tool, model, arm = pair
    body, offset = arm.point(name)
    for q in CONFIGS:
        _set_q(arm, q)
        T = body.getWorldTransform().matrix()
        p_dart = T[:3, :3] @ offset + T[:3, 3]
        assert np.allclose(p_dart, model.point_position(q, name), atol=1e-12)
        # BodyNode.getWorldJacobian has only the dependent DOFs' columns; the skeleton's
        # version is 6 x 6.  Both are [angular; linear].
        J_dart = arm.skeleton.getWorldJacobian(body, offset)
        J_body = body.getWorldJacobian(offset)
        assert np.allclose(J_dart[:, : J_body.shape[1]], J_body, atol=0)
        assert np.allclose(J_dart, model.point_jacobian(q, name), atol=1e-12)


def test_tip_pose_agrees_with_dart(pair):
    tool, model, arm = pair
    for q in CONFIGS:
        _set_q(arm, q)
        R, p = model.tip_pose(q)
        T_tool = arm.tool.getWorldTransform().matrix()
        assert np.allclose(T_tool[:3, :3], R, atol=1e-12)  # tool frame = {6} orientation
        assert np.allclose(T_tool[:3, :3] @ (tool.tip - tool.sensor_offset) + T_tool[:3, 3], p)
        assert np.allclose(
            T_tool[:3, 3], model.link_transforms(q)[6][:3] @ [*tool.sensor_offset, 1]
        )


def test_elbow_is_end_of_upper_arm():
    model = ArmModel()
    # At q = 0 the upper arm points along world x from the shoulder at height d1.
    assert np.allclose(model.point_position(QZ, "elbow"), [0.4318, 0.0, PUMA560[0].d])
    wrist = model.point_position(QN, "wrist")
    assert np.allclose(wrist, model.link_transforms(QN)[6][:3, 3])  # {4}, {5}, {6} coincide


# ---- ArmModel vs physics (no DART) ----------------------------------------------------


def _bodies(tool: Tool | None):
    """(link index, mass, COM in {j}, inertia in {j}) of every rigid body, tool separate."""
    out = [(j + 1, lk.mass, lk.com, lk.inertia) for j, lk in enumerate(PUMA560)]
    if tool is not None:
        out.append((6, tool.mass, tool.com, tool.inertia))
    return out


def _potential(model: ArmModel, q) -> float:
    T = model.link_transforms(q)
    return sum(
        m * GRAVITY * (T[j][:3, :3] @ c + T[j][:3, 3])[2] for j, m, c, _ in _bodies(model.tool)
    )


@pytest.mark.parametrize("tool", [DEFAULT_TOOL, NO_TOOL, ODD_TOOL], ids=list(TOOLS))
def test_gravity_is_gradient_of_potential_energy(tool):
    model = ArmModel(tool=tool)
    h = 1e-6
    for q in CONFIGS:
        grad = np.empty(6)
        for i in range(6):
            e = np.zeros(6)
            e[i] = h
            grad[i] = (_potential(model, q + e) - _potential(model, q - e)) / (2 * h)
        assert np.allclose(model.gravity(q), grad, atol=1e-6)


def _log_so3(R: np.ndarray) -> np.ndarray:
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return w if angle < 1e-12 else w * angle / math.sin(angle)


@pytest.mark.parametrize("tool", [DEFAULT_TOOL, ODD_TOOL], ids=["default", "odd"])
def test_mass_matrix_is_kinetic_energy_and_spd(tool):
    """0.5 dq^T M dq equals the kinetic energy of finite-difference link velocities."""
    model = ArmModel(tool=tool)
    rng = np.random.default_rng(7)
    h = 1e-6
    for q in CONFIGS:
        M = model.mass_matrix(q)
        assert np.allclose(M, M.T, atol=1e-12)
        assert np.linalg.eigvalsh(M).min() > 0
        dq = rng.normal(size=6)
        Tp, Tm = model.link_transforms(q + h * dq), model.link_transforms(q - h * dq)
        energy = 0.0
        for j, m, c, inertia in _bodies(tool):
            v = ((Tp[j][:3, :3] @ c + Tp[j][:3, 3]) - (Tm[j][:3, :3] @ c + Tm[j][:3, 3])) / (2 * h)
            w = _log_so3(Tp[j][:3, :3] @ Tm[j][:3, :3].T) / (2 * h)  # world angular velocity
            R = model.link_transforms(q)[j][:3, :3]
            energy += 0.5 * m * v @ v + 0.5 * w @ (R @ inertia @ R.T) @ w
        assert 0.5 * dq @ M @ dq == pytest.approx(energy, rel=1e-7, abs=1e-9)


def test_point_jacobian_is_derivative_of_point_position():
    model = ArmModel(tool=ODD_TOOL)
    h = 1e-6
    for name in NAMED_POINTS:
        for q in CONFIGS:
            J = model.point_jacobian(q, name)
            for i in range(6):
                e = np.zeros(6)
                e[i] = h
                p_plus, p_minus = (
                    model.point_position(q + e, name),
                    model.point_position(q - e, name),
                )
                dp = (p_plus - p_minus) / (2 * h)
                assert np.allclose(J[3:, i], dp, atol=1e-8)


def test_cache_does_not_leak_between_configurations():
    model = ArmModel()
    q = CONFIGS[4].copy()
    g1 = model.gravity(q)
    q[1] += 0.3  # same array object, new values
    assert not np.allclose(model.gravity(q), g1)
    assert np.allclose(model.gravity(q), ArmModel().gravity(q), atol=0)


# ---- the wrist F/T sensor (weld joint) ------------------------------------------------


@pytest.mark.parametrize("tool", [DEFAULT_TOOL, ODD_TOOL], ids=["default", "odd"])
def test_weld_wrench_is_tool_weight_when_held_still(tool):
    model = ArmModel(tool=tool)
    arm = load_arm(tool=tool)
    g_vec = np.array([0.0, 0.0, -GRAVITY])
    for q in (QN, CONFIGS[5], CONFIGS[6]):
        _set_q(arm, q)
        arm.skeleton.setForces(model.gravity(q))
        arm.world.step()
        assert np.abs(arm.skeleton.getVelocities()).max() < 1e-12  # held still
        T6 = model.link_transforms(q)[6]
        R = T6[:3, :3]
        sensor = R @ tool.sensor_offset + T6[:3, 3]
        com = R @ tool.com + T6[:3, 3]
        weight = tool.mass * g_vec
        expected = np.concatenate([R.T @ np.cross(com - sensor, weight), R.T @ weight])
        wrench = true_wrench_at_sensor(arm)
        assert np.allclose(wrench, expected, atol=1e-9)
        assert np.linalg.norm(wrench[3:]) == pytest.approx(tool.mass * GRAVITY)


# ---- files and validation -------------------------------------------------------------


def test_committed_urdf_is_up_to_date():
    assert URDF_PATH.read_text(encoding="utf-8") == build_urdf()


def test_only_the_tool_tip_can_collide():
    arm = load_arm()
    colliding = [
        (b.getName(), sn.getShape().getType())
        for b in [*arm.links, arm.tool]
        for sn in b.getShapeNodes()
        if sn.hasCollisionAspect()
    ]
    assert colliding == [("tool", "SphereShape")]


def test_unloadable_urdf_raises_model_error(tmp_path):
    # the PUMA's file, damaged after the rig read it
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'>", encoding="utf-8")
    with pytest.raises(ModelError, match=r"broken\.urdf"):
        load_arm(spec=dataclasses.replace(load_arm_spec(), file=bad))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mass": -1.0},
        {"mass": float("nan")},
        {"inertia": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]},  # not symmetric
        {"inertia": np.diag([1.0, -1.0, 1.0])},  # not PSD
        {"com": (0.0, 0.0)},
        {"tip": np.zeros((3, 1))},
    ],
)
def test_tool_validation(kwargs):
    with pytest.raises(ValueError):
        Tool(**kwargs)


def test_dataclasses_are_frozen_values():
    tool = Tool()
    assert tool == DEFAULT_TOOL and hash(tool) == hash(DEFAULT_TOOL)
    assert Tool(mass=2.0) != DEFAULT_TOOL
    with pytest.raises(AttributeError):
        tool.mass = 3.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        tool.com[0] = 1.0  # read-only array
    with pytest.raises(ValueError):
        DHLink(a=0.0, alpha=0.0, d=0.0, mass=-1.0)
