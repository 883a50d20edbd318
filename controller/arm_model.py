"""The controller's model of the arm: Pinocchio, from the URDF the plant loads.

Kinematics and rigid-body dynamics (pose, Jacobians, gravity load, mass matrix) at
1 kHz come from Pinocchio (PyPI ``pin``, the field's rigid-body dynamics library), built
from the rig's URDF of the arm (:class:`forcerig.arm.ArmSpec`; the PUMA 560's
``plant/puma560.urdf`` by default) -- the file the simulator loads -- with the tool the
controller is told it carries put in place of the URDF's own. One forward pass per
configuration (:meth:`ArmModel.update`: forward kinematics, every joint Jacobian, the
frames, the gravity load) serves every query of a control step; the mass matrix is
computed on first use. The Python DH evaluator this replaced cost 170-250 us a step for
the same terms (three passes); ``tests/dh_model.py`` keeps it as the PUMA's oracle that
``tests/test_model.py`` holds this model against, to 1e-9.

Frames: the flange, the arm's named points (``ArmSpec.points``) and the tool tip are
added to the model as frames on their joints, so that every query is one of Pinocchio's
frames; on the PUMA, so are the DH frames {1}..{6} of ``forcerig/robot.py``.

Sign convention of the dynamics:  M(q) q'' + C(q, q') q' + k(q) = tau, so tau = k(q)
(:meth:`ArmModel.gravity`) holds the arm still.  Spatial vectors and Jacobian rows are
ordered [angular; linear] like DART's (Pinocchio's own order is [linear; angular]).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from forcerig.arm import ArmSpec, load_arm_spec
from forcerig.errors import ModelError
from forcerig.robot import (
    DEFAULT_TOOL,
    GRAVITY,
    NAMED_POINTS,
    PUMA560,
    Tool,
    dh_fixed_part,
    frozen_array,
    link_inertial_in_body,
    urdf_path,
)

__all__ = ["ArmModel"]

_ANG_LIN = np.array([3, 4, 5, 0, 1, 2])  # Pinocchio's [linear; angular] -> [angular; linear]
_TOOL_BODY = "tool"  # the URDF's tool link: the F/T sensor frame
_STALE_TOL = 1e-9


class ArmModel:
    """Kinematics and rigid-body dynamics of an arm with a tool, from Pinocchio.

    The arm is a :class:`forcerig.arm.ArmSpec` (default: the PUMA 560). The tool (if any)
    is rigidly attached to the flange frame ({6} on the PUMA); ``None`` is no tool. All
    methods take ``q`` as an (n,) array [rad] and return new numpy arrays. Calling them
    with the q of the last :meth:`update` (the control step's configuration) costs no
    further pass of the model.
    """

    def __init__(self, tool: Tool | None = DEFAULT_TOOL,
                 gravity: Iterable[float] = (0.0, 0.0, -GRAVITY),
                 spec: ArmSpec | None = None) -> None:
        self.tool: Tool | None = tool
        self.spec = spec = spec if spec is not None else load_arm_spec()
        self.n = spec.n
        self.gravity_vector = frozen_array("gravity", list(gravity), (3,))
        path = spec.file
        try:  # the PUMA's file is the rig's URDF itself; another arm's is made from its file
            model = (pin.buildModelFromUrdf(str(urdf_path())) if spec.is_puma
                     else pin.buildModelFromXML(spec.urdf))
        except (RuntimeError, ValueError) as exc:
            raise ModelError(f"Pinocchio could not load the URDF {path}: {exc}") from exc
        if model.nq != spec.n or model.njoints != spec.n + 1:
            raise ModelError(f"{path}: expected a fixed base and {spec.n} revolute joints, "
                             f"Pinocchio read nq = {model.nq}")
        model.gravity = pin.Motion(np.asarray(self.gravity_vector), np.zeros(3))
        jf = model.getJointId(spec.joints[-1])  # the joint that carries the flange
        # the flange frame in that joint's frame: the PUMA's DH {6}; else the flange link's
        F = dh_fixed_part(PUMA560[5]) if spec.is_puma else np.array(spec.flange_frame)
        self._swap_tool(model, path, jf, F)
        # the PUMA's DH frames {1}..{6}, for its own tests and tables
        self._dh = [model.addFrame(pin.Frame(f"dh{j}", j, 0, pin.SE3(dh_fixed_part(link)),
                                             pin.FrameType.OP_FRAME))
                    for j, link in enumerate(PUMA560, start=1)] if spec.is_puma else []
        # A frame added with append_inertia (Pinocchio's default) adds its (zero) inertia
        # to its joint's, which moves the last bits of the joint's inertia. The PUMA's DH
        # frames and its four named points have always been added so, in this order: they
        # still are, so that its runs stay bit for bit what they were; every other frame
        # leaves the inertias alone.
        self._flange = model.addFrame(pin.Frame("rig_flange", jf, 0, pin.SE3(F),
                                                pin.FrameType.OP_FRAME), False)
        self._points: dict[str, int] = {}
        for name, (link, off) in spec.points.items():
            if name == "tip":
                joint, P = jf, F
                off = tuple(tool.tip) if tool is not None else (0.0, 0.0, 0.0)
            else:  # a link's frame in the frame of the joint that moves it
                fr = model.frames[model.getFrameId(link, pin.FrameType.BODY)]
                joint, P = fr.parentJoint, fr.placement.homogeneous
            T = P.copy()
            T[:3, 3] = P[:3, :3] @ np.asarray(off, dtype=float) + P[:3, 3]
            self._points[name] = model.addFrame(
                pin.Frame(f"point_{name}", joint, 0, pin.SE3(T), pin.FrameType.OP_FRAME),
                spec.is_puma and name in NAMED_POINTS)
        self._model = model
        self._data = model.createData()
        self._key: bytes | None = None
        self._q_in: np.ndarray | None = None  # a read-only q last updated for (its object)
        self._M: np.ndarray | None = None
        self._g = np.zeros(spec.n)

    def _swap_tool(self, model: pin.Model, path: object, jf: int, F: np.ndarray) -> None:
        """Put the controller's tool in place of the URDF's default one on the flange.

        The URDF's tool link is merged into the flange joint's body (a fixed joint). The
        default tool (:data:`DEFAULT_TOOL`, the one the rig's URDF is made with) is taken
        out -- on the PUMA what is left must be link 6 of the table, else the file is
        stale -- and the controller's tool goes in, expressed in the joint's frame.
        """
        link = model.inertias[jf] - _tool_inertia(F, DEFAULT_TOOL)
        if self.spec.is_puma:
            com, inertia = link_inertial_in_body(PUMA560[5])
            if not (abs(link.mass - PUMA560[5].mass) < _STALE_TOL
                    and np.allclose(link.lever, com, atol=_STALE_TOL)
                    and np.allclose(link.inertia, inertia, atol=_STALE_TOL)):
                raise ModelError(f"{path}: link 6 and its tool do not match forcerig.robot "
                                 "(run python -m forcerig.plant.make_urdf)")
        model.inertias[jf] = link + _tool_inertia(F, self.tool)

    # ---- the forward pass ------------------------------------------------------------

    def update(self, q: npt.ArrayLike) -> None:
        """One pass for configuration ``q``: kinematics, Jacobians, frames, gravity."""
        if q is self._q_in:  # the step's own q again (every query of a step passes it)
            return
        q_in = q
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,):
            raise ValueError(f"q must have shape ({self.n},), got {q.shape}")
        key = q.tobytes()
        if key == self._key:
            return
        m, d = self._model, self._data
        pin.computeJointJacobians(m, d, q)  # forward kinematics too
        pin.updateFramePlacements(m, d)
        self._g = pin.computeGeneralizedGravity(m, d, q).copy()
        self._M = None
        self._q = q.copy()
        self._key = key
        # the array object itself, when the caller may not change it behind our back
        self._q_in = q_in if isinstance(q_in, np.ndarray) and not q_in.flags.writeable \
            else None

    # ---- kinematics ------------------------------------------------------------------

    @property
    def point_names(self) -> tuple[str, ...]:
        """Names accepted by :meth:`point_position` and :meth:`point_jacobian`."""
        return tuple(self._points)

    def _point(self, name: str) -> int:
        try:
            return self._points[name]
        except KeyError:
            raise KeyError(f"unknown point {name!r}; known: {sorted(self._points)}") from None

    def flange_rotation(self, q: npt.ArrayLike) -> np.ndarray:
        """R_0_F (3x3) of the flange frame in the world (the F/T sensor's axes)."""
        self.update(q)
        return self._data.oMf[self._flange].rotation.copy()

    def link_transforms(self, q: npt.ArrayLike) -> list[np.ndarray]:
        """Homogeneous transforms T_0_j (4x4) of the PUMA's DH frames {0}..{6} in the world."""
        if not self._dh:
            raise ModelError(f"the arm {self.spec.name} has no DH frames (the PUMA has)")
        self.update(q)
        return [np.eye(4)] + [self._data.oMf[f].homogeneous.copy() for f in self._dh]

    def link_rotation(self, q: npt.ArrayLike, j: int) -> np.ndarray:
        """R_0_j (3x3) of the PUMA's DH frame {j} in the world."""
        if not self._dh:
            raise ModelError(f"the arm {self.spec.name} has no DH frames (the PUMA has)")
        self.update(q)
        return np.eye(3) if j == 0 else self._data.oMf[self._dh[j - 1]].rotation.copy()

    def point_position(self, q: npt.ArrayLike, name: str) -> np.ndarray:
        """World position (3,) of a named point (see :data:`NAMED_POINTS`)."""
        f = self._point(name)
        self.update(q)
        return self._data.oMf[f].translation.copy()

    def point_jacobian(self, q: npt.ArrayLike, name: str) -> np.ndarray:
        """Geometric Jacobian (6, n) of a named point, world coordinates.

        Rows are [angular; linear]: ``[w; v] = J q'`` with ``w`` the angular velocity of
        the point's link and ``v`` the linear velocity of the point.  Same layout as
        DART's ``BodyNode.getWorldJacobian(offset)``.
        """
        f = self._point(name)
        self.update(q)
        J = pin.getFrameJacobian(self._model, self._data, f, pin.LOCAL_WORLD_ALIGNED)
        return J[_ANG_LIN]

    def tip_pose(self, q: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Tool frame pose: (R_0_F (3, 3) of the flange, tool tip position (3,)) in the world."""
        self.update(q)
        tip = self._data.oMf[self._points["tip"]]
        return tip.rotation.copy(), tip.translation.copy()

    # ---- dynamics --------------------------------------------------------------------

    def mass_matrix(self, q: npt.ArrayLike) -> np.ndarray:
        """Joint-space mass matrix M(q) (n, n), tool included, no rotor inertia."""
        self.update(q)
        if self._M is None:
            M = pin.crba(self._model, self._data, self._q)
            self._M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        return self._M.copy()

    def gravity(self, q: npt.ArrayLike) -> np.ndarray:
        """Gravity load k(q) (n,) [N m]: the joint torques that hold the arm still."""
        self.update(q)
        return self._g.copy()


def _tool_inertia(F: np.ndarray, tool: Tool | None) -> pin.Inertia:
    """The tool's spatial inertia in the flange joint's body frame (F: the flange frame in
    that frame; DH {6} on the PUMA)."""
    if tool is None or tool.mass == 0.0:
        return pin.Inertia.Zero()
    R = F[:3, :3]
    return pin.Inertia(tool.mass, R @ np.asarray(tool.com) + F[:3, 3],
                       R @ np.asarray(tool.inertia) @ R.T)
