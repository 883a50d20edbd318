"""What the tool tip can touch: free space, a rigid wall, a mass-spring-damper surface.

The wall is a static box whose face is the plane through ``point`` with outward
``normal``. The surface is a plate of mass M_E on a prismatic joint along the normal;
its spring-damper (K_E, D_E) is applied explicitly with ``setForce`` every step
(measured: DART's implicit joint spring settles ~10% off in contact). Contact is
DART's, between the tool-tip sphere and the box, so it is unilateral and can break.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import dartpy as dart
import numpy as np
from numpy.typing import NDArray

from forcerig.plant.config import EnvironmentCfg

PLATE = (0.2, 0.6, 0.6)  # box size along (normal, t1, t2), m


def _frame_from_normal(normal: NDArray[np.float64]) -> NDArray[np.float64]:
    """A rotation whose x axis is ``normal`` (unit)."""
    n = normal / np.linalg.norm(normal)
    helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(helper, n)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    return np.column_stack([n, t1, t2])


@dataclass
class Environment:
    """The environment in the DART world and how to read its contact with the tool."""

    cfg: EnvironmentCfg
    skeleton: dart.dynamics.Skeleton | None = None
    joint: dart.dynamics.Joint | None = None
    body: dart.dynamics.BodyNode | None = None
    _tool_objects: dict[Any, bool] = field(default_factory=dict, repr=False)

    @property
    def kind(self) -> str:
        """free | wall | msd."""
        return self.cfg.kind

    def apply_forces(self) -> None:
        """Before a step: the surface's explicit spring-damper force along its normal."""
        if self.kind == "msd" and self.joint is not None:
            x = self.joint.getPosition(0)
            v = self.joint.getVelocity(0)
            self.joint.setForce(0, -self.cfg.k_e * x - self.cfg.d_e * v)

    def displacement(self) -> float:
        """Surface displacement along its outward normal, m (0 for free/wall)."""
        if self.kind == "msd" and self.joint is not None:
            return float(self.joint.getPosition(0))
        return 0.0

    def contact_force(
        self, world: dart.simulation.World, tool: dart.dynamics.BodyNode
    ) -> tuple[bool, NDArray[np.float64]]:
        """After a step: (touching?, force of the environment on the tool, world, N)."""
        if self.body is None:
            return False, np.zeros(3)
        contacts = world.getLastCollisionResult().getContacts()
        if not contacts:
            return False, np.zeros(3)
        fx = fy = fz = 0.0
        touching = False
        on_tool = self._on_tool
        for c in contacts:
            # Contact.force is the force on collisionObject1 (tests/test_plant_env.py); which is 1
            # is not fixed, so look at the body each shape hangs on
            sign = 0.0
            if on_tool(c.collisionObject1, tool):
                sign = 1.0
            elif on_tool(c.collisionObject2, tool):
                sign = -1.0
            if sign:
                x, y, z = c.force.tolist()
                fx, fy, fz = fx + sign * x, fy + sign * y, fz + sign * z
                touching = True
        return touching, np.array([fx, fy, fz])

    def _on_tool(self, obj: dart.collision.CollisionObject, tool: dart.dynamics.BodyNode) -> bool:
        """Whether a collision object's shape hangs on ``tool``, remembered per pair: the
        world's collision objects live as long as the world, and dartpy hands back the same
        Python object for each (the lookup through its shape frame was a third of the
        contact query's cost, every step in contact)."""
        key = (obj, tool)
        known = self._tool_objects.get(key)
        if known is None:
            if len(self._tool_objects) > 64:  # should objects ever be new ones, stay small
                self._tool_objects.clear()
            known = self._tool_objects[key] = _body_of(obj) == tool
        return known


def _body_of(obj: dart.collision.CollisionObject) -> dart.dynamics.BodyNode | None:
    """The body a collision object's shape is attached to (None for a bare frame)."""
    frame = obj.getShapeFrame()
    get = getattr(frame, "getBodyNodePtr", None)
    if get is None:
        parent = frame.getParentFrame()
        return parent if isinstance(parent, dart.dynamics.BodyNode) else None
    return get()


def build_environment(world: dart.simulation.World, cfg: EnvironmentCfg) -> Environment:
    """Add the scenario's environment to ``world``."""
    env = Environment(cfg)
    if cfg.kind == "free":
        return env
    n = np.asarray(cfg.normal, dtype=float)
    n /= np.linalg.norm(n)
    R = _frame_from_normal(n)
    skel = dart.dynamics.Skeleton(f"env_{cfg.kind}")
    T = dart.math.Isometry3()
    T.set_rotation(R)
    # the box centre sits half a thickness behind the surface
    T.set_translation(np.asarray(cfg.point, dtype=float) - n * PLATE[0] / 2)
    if cfg.kind == "wall":
        joint, body = skel.createWeldJointAndBodyNodePair()
        joint.setTransformFromParentBodyNode(T)
    else:
        props = dart.dynamics.PrismaticJointProperties()
        props.mT_ParentBodyToJoint = T
        props.mAxis = np.array([1.0, 0.0, 0.0])
        joint, body = skel.createPrismaticJointAndBodyNodePair(None, props)
        body.setMass(cfg.m_e)
        body.setGravityMode(False)  # the surface rests at x = 0; gravity would shift it
        joint.setSpringStiffness(0, 0.0)
        joint.setDampingCoefficient(0, 0.0)
        env.joint = joint
    body.setName(f"env_{cfg.kind}_body")
    shape = body.createShapeNode(dart.dynamics.BoxShape(np.array(PLATE)))
    shape.createCollisionAspect()
    shape.createDynamicsAspect().setFrictionCoeff(cfg.friction)
    shape.createVisualAspect()
    world.addSkeleton(skel)
    env.skeleton, env.body = skel, body
    return env
