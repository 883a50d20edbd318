"""The plant's environment, disturbances and torque handling (DART, kept fast).

- ``plant.disturbance.disturbance_force``: each kind at chosen times against hand values.
- ``plant.environment``: a probe (a sphere on a prismatic joint) pushed into the rigid
  wall and into the mass-spring-damper surface; contact is unilateral.
- ``plant.node.Plant``: torque checks against the URDF's effort limits, the watchdog
  hold, and the arm's tool tip pushed into a wall.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import dartpy as dart
import numpy as np
import pytest

from forcerig.arm import TIP_RADIUS
from forcerig.controller.arm_model import ArmModel
from forcerig.plant.disturbance import disturbance_force
from forcerig.plant.environment import build_environment
from forcerig.plant.model import URDF_PATH
from forcerig.plant.node import Plant
from forcerig.rig.scenario import DisturbanceCfg, EnvironmentCfg, from_dict
from forcerig.robot import Tool

F = [3.0, -4.0, 12.0]

# ---- disturbance_force -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("cfg", "t", "expected"),
    [
        (DisturbanceCfg(kind="none", force=F), 0.0, [0.0, 0.0, 0.0]),
        (DisturbanceCfg(kind="none", force=F), 7.0, [0.0, 0.0, 0.0]),
        (DisturbanceCfg(kind="constant", force=F, t_on=5.0), 0.0, F),
        (DisturbanceCfg(kind="constant", force=F), 100.0, F),
        (DisturbanceCfg(kind="step", force=F, t_on=0.2), 0.1999, [0.0, 0.0, 0.0]),
        (DisturbanceCfg(kind="step", force=F, t_on=0.2), 0.2, F),
        (DisturbanceCfg(kind="step", force=F, t_on=0.2), 50.0, F),
        (DisturbanceCfg(kind="ramp", force=F, t_on=0.5, ramp_time=2.0), 0.4, [0.0, 0.0, 0.0]),
        (DisturbanceCfg(kind="ramp", force=F, t_on=0.5, ramp_time=2.0), 1.0,
         [0.75, -1.0, 3.0]),  # a quarter of the way up
        (DisturbanceCfg(kind="ramp", force=F, t_on=0.5, ramp_time=2.0), 2.0,
         [2.25, -3.0, 9.0]),  # three quarters
        (DisturbanceCfg(kind="ramp", force=F, t_on=0.5, ramp_time=2.0), 2.5, F),
        (DisturbanceCfg(kind="ramp", force=F, t_on=0.5, ramp_time=2.0), 9.0, F),
        (DisturbanceCfg(kind="pulse", force=F, t_on=0.1, t_off=0.3), 0.099, [0.0, 0.0, 0.0]),
        (DisturbanceCfg(kind="pulse", force=F, t_on=0.1, t_off=0.3), 0.1, F),
        (DisturbanceCfg(kind="pulse", force=F, t_on=0.1, t_off=0.3), 0.2999, F),
        (DisturbanceCfg(kind="pulse", force=F, t_on=0.1, t_off=0.3), 0.3, [0.0, 0.0, 0.0]),
        (DisturbanceCfg(kind="pulse", force=F, t_on=0.1), 1e6, F),  # t_off = inf: never ends
    ],
)
def test_disturbance_force_piecewise_kinds(cfg, t, expected):
    np.testing.assert_allclose(disturbance_force(cfg, t), expected, rtol=0, atol=1e-12)


SINE = DisturbanceCfg(kind="sinusoid", force=[0.0, 0.0, -10.0], offset=[1.0, 2.0, 0.0],
                      freq=2.0, t_on=0.1)


@pytest.mark.parametrize(
    ("t", "expected"),
    [
        (0.05, [0.0, 0.0, 0.0]),  # before t_on: nothing
        (0.1, [1.0, 2.0, 0.0]),  # sin(0) = 0: the mean
        (0.1 + 0.125, [1.0, 2.0, -10.0]),  # a quarter period of 2 Hz: peak
        (0.1 + 0.25, [1.0, 2.0, 0.0]),  # half period
        (0.1 + 0.375, [1.0, 2.0, 10.0]),  # three quarters: trough
        (0.1 + 1 / 24, [1.0, 2.0, -5.0]),  # 30 degrees: sin = 1/2
    ],
)
def test_disturbance_force_sinusoid(t, expected):
    np.testing.assert_allclose(disturbance_force(SINE, t), expected, rtol=0, atol=1e-9)


def test_disturbance_force_returns_a_fresh_array():
    cfg = DisturbanceCfg(kind="constant", force=F)
    a = disturbance_force(cfg, 0.0)
    a[0] = 99.0
    np.testing.assert_array_equal(disturbance_force(cfg, 0.0), F)


# ---- the environment, with a probe -----------------------------------------------------

PROBE_R = 0.01
PUSH = 20.0


def _probe(cfg: EnvironmentCfg, start: float, axis=(1.0, 0.0, 0.0)):
    """A 1 kg sphere on a prismatic joint along ``axis`` through the origin."""
    world = dart.simulation.World()
    world.setTimeStep(0.001)
    env = build_environment(world, cfg)
    sk = dart.dynamics.Skeleton("probe")
    p = dart.dynamics.PrismaticJointProperties()
    p.mAxis = np.asarray(axis, dtype=float)
    j, b = sk.createPrismaticJointAndBodyNodePair(None, p)
    b.setName("tool")
    b.setMass(1.0)
    b.setGravityMode(False)
    sn = b.createShapeNode(dart.dynamics.SphereShape(PROBE_R))
    sn.createCollisionAspect()
    sn.createDynamicsAspect()
    j.setPosition(0, start)
    world.addSkeleton(sk)
    return world, env, j, b


def _push(world, env, j, b, force: float, steps: int):
    """Push along the joint axis; the per-step (touching, contact force) readings."""
    out = []
    for _ in range(steps):
        env.apply_forces()
        j.setForce(0, force)
        world.step()
        out.append(env.contact_force(world, b))
    return out


WALL = EnvironmentCfg(kind="wall", point=[0.6, 0.0, 0.0], normal=[-1.0, 0.0, 0.0])
MSD = EnvironmentCfg(kind="msd", point=[0.6, 0.0, 0.0], normal=[-1.0, 0.0, 0.0], k_e=5000.0)


def test_probe_on_wall_reads_the_push_back_and_stops_at_the_plane():
    world, env, j, b = _probe(WALL, 0.55)
    readings = _push(world, env, j, b, PUSH, 3000)
    touching, f = readings[-1]
    assert touching
    np.testing.assert_allclose(f, [-PUSH, 0.0, 0.0], atol=1e-6)
    # the mean over the settled part is the push, whatever an odd step reads
    mean = np.mean([r[1] for r in readings[-1000:]], axis=0)
    np.testing.assert_allclose(mean, [-PUSH, 0.0, 0.0], atol=1e-3)
    assert j.getPosition(0) == pytest.approx(0.6 - PROBE_R, abs=1e-6)
    assert abs(j.getVelocity(0)) < 1e-9
    assert env.displacement() == 0.0


def test_probe_on_slanted_wall_is_pushed_back_along_the_normal():
    n = np.array([-1.0, 0.0, 1.0]) / math.sqrt(2.0)
    s_plane = 0.3  # the probe moves along -n through the origin; the plane crosses it here
    point = s_plane * -n
    cfg = EnvironmentCfg(kind="wall", point=point.tolist(), normal=n.tolist())
    world, env, j, b = _probe(cfg, s_plane - 0.05, axis=-n)
    touching, f = _push(world, env, j, b, PUSH, 2000)[-1]
    assert touching
    np.testing.assert_allclose(f, PUSH * n, atol=1e-5)
    assert j.getPosition(0) == pytest.approx(s_plane - PROBE_R, abs=1e-6)


def test_probe_on_msd_surface_settles_at_f_over_k():
    world, env, j, b = _probe(MSD, 0.55)
    touching, f = _push(world, env, j, b, PUSH, 3000)[-1]
    assert touching
    np.testing.assert_allclose(f, [-PUSH, 0.0, 0.0], atol=1e-6)
    # explicit spring (plant/environment.py): the exact equilibrium K_E x = F, along the normal
    assert env.displacement() == pytest.approx(-PUSH / 5000.0, abs=1e-6)
    # the face gave way by F/K_E, away from the probe (along +x, against the normal)
    assert j.getPosition(0) == pytest.approx(0.6 + PUSH / 5000.0 - PROBE_R, abs=1e-6)


@pytest.mark.parametrize("cfg", [WALL, MSD], ids=["wall", "msd"])
def test_contact_is_unilateral(cfg):
    world, env, j, b = _probe(cfg, 0.55)
    assert _push(world, env, j, b, PUSH, 3000)[-1][0]
    back = _push(world, env, j, b, -PUSH, 300)
    # the surface can only push: never a force towards it
    assert all(f[0] <= 1e-9 for _, f in back)
    touching, f = back[-1]
    assert not touching
    np.testing.assert_array_equal(f, np.zeros(3))
    assert j.getPosition(0) < 0.6 - PROBE_R - 0.1  # it left


def test_free_environment_never_touches():
    world, env, j, b = _probe(EnvironmentCfg(kind="free"), 0.55)
    assert env.skeleton is None and world.getNumSkeletons() == 1
    touching, f = _push(world, env, j, b, PUSH, 200)[-1]
    assert not touching
    np.testing.assert_array_equal(f, np.zeros(3))
    assert j.getPosition(0) > 0.6  # nothing stopped it


# ---- plant.node.Plant --------------------------------------------------------------------


def _urdf_effort_limits() -> np.ndarray:
    root = ET.parse(URDF_PATH).getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    return np.array([float(joints[f"joint{i}"].find("limit").get("effort"))
                     for i in range(1, 7)])


@pytest.fixture(scope="module")
def plant():
    return Plant(from_dict({}))


LIMIT = _urdf_effort_limits()


def test_plant_limits_are_the_urdf_efforts(plant):
    np.testing.assert_allclose(plant.tau_limit, LIMIT, rtol=1e-12)


@pytest.mark.parametrize(
    "tau",
    [
        [np.nan, 0, 0, 0, 0, 0],
        [0, 0, np.inf, 0, 0, 0],
        [0, 0, 0, 0, 0, -np.inf],
        [0, 0, 0, 0, 0],
        [0, 0, 0, 0, 0, 0, 0],
    ],
    ids=["nan", "inf", "-inf", "five", "seven"],
)
def test_check_torque_refuses_non_finite_and_wrong_size(plant, tau):
    got, why = plant.check_torque(tau)
    assert got is None
    assert why.startswith("refused")


def test_check_torque_refuses_absurd_torque(plant):
    tau = 0.1 * LIMIT
    tau[3] = -10.5 * LIMIT[3]
    got, why = plant.check_torque(tau.tolist())
    assert got is None
    assert "absurd" in why and "10" in why


def test_check_torque_absurd_factor_comes_from_the_scenario():
    p = Plant(from_dict({"plant": {"absurd_factor": 3.0}}))
    tau = np.zeros(6)
    tau[1] = 4.0 * LIMIT[1]
    assert p.check_torque(tau.tolist())[0] is None
    tau[1] = 2.5 * LIMIT[1]
    got, why = p.check_torque(tau.tolist())
    assert why == "saturated"
    assert got[1] == pytest.approx(LIMIT[1])


def test_check_torque_saturates_above_the_limit(plant):
    tau = np.array([2.0, 0.5, -3.0, 0.99, 1.5, -0.2]) * LIMIT
    got, why = plant.check_torque(tau.tolist())
    assert why == "saturated"
    expected = np.array([1.0, 0.5, -1.0, 0.99, 1.0, -0.2]) * LIMIT
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_check_torque_passes_normal_torque(plant):
    tau = [10.0, -50.0, 30.0, 1.0, -2.0, 0.5]
    got, why = plant.check_torque(tau)
    assert why == "ok"
    np.testing.assert_array_equal(got, tau)


def test_hold_torque_at_rest_is_gravity_of_the_independent_model(plant):
    q0 = np.asarray(from_dict({}).plant.q0)
    np.testing.assert_allclose(plant.q(), q0)
    model = ArmModel(tool=Tool(mass=1.0))
    np.testing.assert_allclose(plant.hold_torque(), model.gravity(q0), atol=1e-6)


def test_hold_torque_keeps_the_arm_still():
    p = Plant(from_dict({}))
    q0 = p.q()
    for k in range(200):
        p.step(p.hold_torque(), k * 0.001)
    assert np.max(np.abs(p.dq())) < 1e-9
    np.testing.assert_allclose(p.q(), q0, atol=1e-9)
    assert not p.last.in_contact
    np.testing.assert_array_equal(p.last.f_dist_W, np.zeros(3))


def test_hold_torque_damps_motion():
    p = Plant(from_dict({"plant": {"dq0": [0.5, -0.5, 0.5, 1.0, -1.0, 1.0]}}))
    dq_start = np.abs(p.dq()).max()
    for k in range(500):
        p.step(p.hold_torque(), k * 0.001)
    assert np.abs(p.dq()).max() < 0.1 * dq_start


def _tip_into_wall():
    """The tool tip 2 mm in front of a wall, pushed into it by 20 N at the tip."""
    tip = Plant(from_dict({})).tip()
    wall_x = tip[0] + TIP_RADIUS + 0.002
    scen = from_dict({
        "environment": {"kind": "wall", "point": [wall_x, tip[1], tip[2]],
                        "normal": [-1.0, 0.0, 0.0]},
        "disturbance": {"kind": "constant", "point": "tip", "force": [PUSH, 0.0, 0.0]},
    })
    p = Plant(scen)
    for k in range(1500):
        r = p.step(p.hold_torque(), k * scen.run.dt)
    return p, r, wall_x


@pytest.fixture(scope="module")
def tip_in_wall():
    return _tip_into_wall()


def test_arm_pushed_into_wall_stops_at_the_plane_and_the_world_sees_the_contact(tip_in_wall):
    p, r, wall_x = tip_in_wall
    assert np.max(np.abs(p.dq())) < 1e-6
    assert r.tip_W[0] == pytest.approx(wall_x - TIP_RADIUS, abs=1e-6)
    np.testing.assert_allclose(r.f_dist_W, [PUSH, 0.0, 0.0])
    # DART's own contact list: Contact.force acts on collisionObject1 (checked here); the
    # tool's collision shape is the tip sphere
    tool_shapes = {sn.getName() for sn in p.arm.tool.getShapeNodes()}
    total = np.zeros(3)
    for c in p.world.getLastCollisionResult().getContacts():
        if c.collisionObject1.getShapeFrame().getName() in tool_shapes:
            total += np.asarray(c.force)
        elif c.collisionObject2.getShapeFrame().getName() in tool_shapes:
            total -= np.asarray(c.force)
    np.testing.assert_allclose(total, [-PUSH, 0.0, 0.0], atol=1e-4)


def test_sensor_wrench_includes_the_contact(tip_in_wall):
    """At rest the tool carries its weight, the push and the wall's reaction.

    The sensor (the tool acting on the flange) reads their sum: the push and the contact
    cancel, so it reads the weight alone -- without the contact it would read 20 N more.
    """
    p, r, _ = tip_in_wall
    R_W_S = p.arm.tool.getWorldTransform().matrix()[:3, :3]
    f_W = R_W_S @ r.wrench_S[3:]
    weight = np.array([0.0, 0.0, -9.81 * 1.0])
    np.testing.assert_allclose(f_W, weight, atol=1e-3)
    # torque about the sensor: the weight at the tool COM (0.06 m out along z of {6})
    com_W = R_W_S @ np.array([0.0, 0.0, 0.06])
    np.testing.assert_allclose(R_W_S @ r.wrench_S[:3], np.cross(com_W, weight), atol=1e-3)


def test_plant_truth_reports_the_contact_balancing_the_push(tip_in_wall):
    _, r, _ = tip_in_wall
    assert r.in_contact
    np.testing.assert_allclose(r.f_contact_W, [-PUSH, 0.0, 0.0], atol=1e-3)
