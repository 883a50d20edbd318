"""The PUMA 560 as a robot description: its DH table, limits, tool and named points.

A leaf of the package (it imports only numpy): the plant builds its DART skeleton and
URDF from it, the controller its own model of the arm (``controller/arm_model.py``).

Why this module exists
----------------------
The controller needs the arm's kinematics and dynamics (gravity load, mass matrix,
Jacobians) at 1 kHz, and the simulator (``plant/``) needs the same robot as a URDF.
Both are built from the one parameter table below: the URDF is generated from it
(``plant/make_urdf.py``), DART evaluates the URDF with its own algorithms, and so does
the controller's model (``controller/arm_model.py``, Pinocchio). ``tests/test_model.py``
checks them against each other and against the table evaluated directly with link
Jacobians (``tests/dh_model.py``), which catches mistakes in frames and units on any
side.

Parameter set
-------------
Corke & Armstrong-Hélouvry, "A search for consensus among model parameters reported for
the PUMA 560 robot", ICRA 1994, as tabulated in Peter Corke's Robotics Toolbox for Python
(``roboticstoolbox.models.DH.Puma560``, the current version with the pedestal height
d1 = 26.45 in).  Standard (distal) Denavit-Hartenberg convention, SI units:

    A_{j-1,j}(q_j) = Rz(q_j + offset_j) Tz(d_j) Tx(a_j) Rx(alpha_j)

====  ========  =========  ========  ======  ===================  =======================
 j     a [m]     alpha      d [m]     m [kg]  r (COM in {j}) [m]   I (about COM, {j}) diag
====  ========  =========  ========  ======  ===================  =======================
 1     0          +pi/2     0.67183   0       (0, 0, 0)            (0, 0.35, 0)
 2     0.4318     0         0         17.4    (-0.3638, 0.006,     (0.13, 0.524, 0.539)
                                              0.2275)
 3     0.0203     -pi/2     0.15005   4.8     (-0.0203, -0.0141,   (0.066, 0.086, 0.0125)
                                              0.070)
 4     0          +pi/2     0.4318    0.82    (0, 0.019, 0)        (1.8e-3, 1.3e-3, 1.8e-3)
 5     0          -pi/2     0         0.34    (0, 0, 0)            (0.3e-3, 0.4e-3, 0.3e-3)
 6     0          0         0         0.09    (0, 0, 0.032)        (0.15e-3, 0.15e-3, 0.04e-3)
====  ========  =========  ========  ======  ===================  =======================

All offsets are 0 and all products of inertia are 0 in the source.  The COM offsets r_j
and inertias I_j are expressed in the *distal* frame {j} (the frame the link carries at
its far end), not in the frame at the joint.  Link 1 has m = 0 (Armstrong found no
value; it does not enter the equations because link 1 only spins about the vertical
joint-1 axis, for which only I_1yy = 0.35 matters).

The base frame {0} is the world frame: the robot stands at the origin, z up, and
gravity is 9.81 m/s^2 along world -z.

Motor (rotor) inertia is *not* part of this model because DART cannot represent it (no
armature setting); :data:`MOTOR_INERTIA_REFLECTED` documents the values that the real
arm would add to the diagonal of M(q).

Sign convention of the dynamics:  M(q) q'' + C(q, q') q' + k(q) = tau, so tau = k(q)
(:meth:`ArmModel.gravity`) holds the arm still.  Spatial vectors and Jacobian rows are
ordered [angular; linear] like DART's.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = [
    "DEFAULT_TOOL",
    "EFFORT_LIMITS",
    "GRAVITY",
    "JOINT_LIMITS",
    "MOTOR_GEAR_RATIO",
    "MOTOR_INERTIA",
    "MOTOR_INERTIA_REFLECTED",
    "NAMED_POINTS",
    "POINT_NAMES",
    "PUMA560",
    "QN",
    "QR",
    "QS",
    "QZ",
    "VELOCITY_LIMITS",
    "DHLink",
    "Tool",
    "cylinder_inertia",
    "cylinder_tool",
]

#: Standard gravity used throughout the rig [m/s^2].
GRAVITY = 9.81

_INCH = 0.0254
_DEG = math.pi / 180.0

# --------------------------------------------------------------------------------------
# Validation helpers (the dataclasses below are frozen and validated on construction)
# --------------------------------------------------------------------------------------


def _finite_float(name: str, value: float) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return x


def frozen_array(name: str, value: npt.ArrayLike, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)  # always a copy: callers cannot mutate it later
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric with shape {shape}, got {value!r}") from exc
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    arr.flags.writeable = False
    return arr


def _inertia_tensor(name: str, value: npt.ArrayLike) -> np.ndarray:
    """A 3x3 symmetric positive semidefinite inertia tensor (read-only copy)."""
    arr = frozen_array(name, value, (3, 3))
    scale = max(1.0, float(np.max(np.abs(arr))))
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-12 * scale):
        raise ValueError(f"{name} must be symmetric, got {arr.tolist()}")
    if float(np.min(np.linalg.eigvalsh(arr))) < -1e-12 * scale:
        raise ValueError(f"{name} must be positive semidefinite, got {arr.tolist()}")
    return arr


def _key(obj: object) -> tuple:
    """Hashable value of a dataclass whose fields may be numpy arrays."""
    out = []
    for f in fields(obj):  # type: ignore[arg-type]
        v = getattr(obj, f.name)
        out.append(tuple(np.asarray(v).ravel().tolist()) if isinstance(v, np.ndarray) else v)
    return tuple(out)


class _ArrayValue:
    """Value semantics (==, hash) for frozen dataclasses holding read-only arrays.

    The generated dataclass ``__eq__`` would compare arrays element-wise and fail with
    "truth value of an array is ambiguous"; comparing the flattened values is what a
    caller means by "the same link / the same tool".
    """

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return _key(self) == _key(other)

    def __hash__(self) -> int:
        return hash(_key(self))


def cylinder_inertia(mass: float, radius: float, length: float) -> np.ndarray:
    """Inertia about the COM of a solid cylinder whose axis is z [kg m^2]."""
    ixx = mass * (3.0 * radius**2 + length**2) / 12.0
    izz = mass * radius**2 / 2.0
    return np.diag([ixx, ixx, izz])


# --------------------------------------------------------------------------------------
# The parameter table
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DHLink(_ArrayValue):
    """One link in standard DH form with its rigid-body parameters.

    Attributes:
        a, alpha, d, offset: DH link length [m], twist [rad], offset [m] and joint-angle
            offset [rad]; ``A = Rz(q + offset) Tz(d) Tx(a) Rx(alpha)``.
        mass: link mass [kg], >= 0.
        com: centre of mass (3,) [m], expressed in the link's distal DH frame {j}.
        inertia: 3x3 inertia tensor about the COM [kg m^2], axes of frame {j}.  Only
            positive semidefiniteness is required (link 1 of the published set is a
            lumped term that violates the triangle inequality).
    """

    a: float
    alpha: float
    d: float
    offset: float = 0.0
    mass: float = 0.0
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def __post_init__(self) -> None:
        for name in ("a", "alpha", "d", "offset", "mass"):
            object.__setattr__(self, name, _finite_float(name, getattr(self, name)))
        if self.mass < 0.0:
            raise ValueError(f"mass must be >= 0, got {self.mass}")
        object.__setattr__(self, "com", frozen_array("com", self.com, (3,)))
        object.__setattr__(self, "inertia", _inertia_tensor("inertia", self.inertia))


def _link(a, alpha, d, m, r, i_diag) -> DHLink:
    return DHLink(a=a, alpha=alpha, d=d, offset=0.0, mass=m, com=r, inertia=np.diag(i_diag))


#: The PUMA 560 (Corke & Armstrong-Hélouvry 1994, via roboticstoolbox ``DH.Puma560``).
PUMA560: tuple[DHLink, ...] = (
    _link(0.0, math.pi / 2, 26.45 * _INCH, 0.0, (0.0, 0.0, 0.0), (0.0, 0.35, 0.0)),
    _link(0.4318, 0.0, 0.0, 17.4, (-0.3638, 0.006, 0.2275), (0.13, 0.524, 0.539)),
    _link(0.0203, -math.pi / 2, 0.15005, 4.8, (-0.0203, -0.0141, 0.070), (0.066, 0.086, 0.0125)),
    _link(0.0, math.pi / 2, 0.4318, 0.82, (0.0, 0.019, 0.0), (1.8e-3, 1.3e-3, 1.8e-3)),
    _link(0.0, -math.pi / 2, 0.0, 0.34, (0.0, 0.0, 0.0), (0.3e-3, 0.4e-3, 0.3e-3)),
    _link(0.0, 0.0, 0.0, 0.09, (0.0, 0.0, 0.032), (0.15e-3, 0.15e-3, 0.04e-3)),
)

#: Named joint configurations of the toolbox [rad].
QZ = np.zeros(6)  # zero angles, "L" shape
QR = np.array([0.0, math.pi / 2, -math.pi / 2, 0.0, 0.0, 0.0])  # ready, arm straight up
QS = np.array([0.0, 0.0, -math.pi / 2, 0.0, 0.0, 0.0])  # stretched out along x
QN = np.array([0.0, math.pi / 4, math.pi, 0.0, math.pi / 4, 0.0])  # nominal table-top pose
for _q in (QZ, QR, QS, QN):
    _q.flags.writeable = False
del _q

#: Motor rotor inertia Jm [kg m^2] and gear ratio G of the toolbox table (G < 0 means the
#: motor turns the other way).  Documentation only: not part of the model (DART cannot
#: hold rotor inertia).
MOTOR_INERTIA = (200e-6, 200e-6, 200e-6, 33e-6, 33e-6, 33e-6)
MOTOR_GEAR_RATIO = (-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686)
#: Reflected rotor inertia Jm G^2 per joint [kg m^2] that the real arm adds to diag(M):
#: about (0.784, 2.325, 0.577, 0.191, 0.171, 0.194).  Documentation only.
MOTOR_INERTIA_REFLECTED: tuple[float, ...] = tuple(
    jm * g * g for jm, g in zip(MOTOR_INERTIA, MOTOR_GEAR_RATIO, strict=True)
)

#: Joint position limits [rad] (lower, upper) in this DH convention.  Source: the
#: toolbox's Puma560 ``qlim`` values after Wang & Chen, IEEE Trans. RA 7(4) 1991 (the
#: toolbox later replaced the ranges of joints 2-4 by the Unimation-manual ranges
#: +-110, +-135, +-266 deg, which are stated in Unimation's own zero convention).
#: Not enforced by the simulator unless enabled per joint.  Note that QN has
#: q3 = pi, which is outside (-225, 45) deg as written; -pi is the same angle inside.
JOINT_LIMITS: tuple[tuple[float, float], ...] = (
    (-160 * _DEG, 160 * _DEG),
    (-45 * _DEG, 225 * _DEG),
    (-225 * _DEG, 45 * _DEG),
    (-110 * _DEG, 170 * _DEG),
    (-100 * _DEG, 100 * _DEG),
    (-266 * _DEG, 266 * _DEG),
)

#: Peak joint torques [N m] as commonly quoted for the PUMA 560 in the control and
#: time-optimal-trajectory literature (values derived from Unimation motor data).  The
#: toolbox table itself has no torque ratings; this list was not checked against a
#: primary source here.  Written into the URDF as joint effort limits.
EFFORT_LIMITS: tuple[float, ...] = (97.6, 186.4, 89.4, 24.2, 20.1, 21.3)

#: Joint speed limits [rad/s]: nominal values chosen for the simulator's sanity checks
#: (no datasheet source; the real arm's tool speed is about 1 m/s).
VELOCITY_LIMITS: tuple[float, ...] = (4.0, 4.0, 4.0, 8.0, 8.0, 8.0)


# --------------------------------------------------------------------------------------
# The tool behind the wrist F/T sensor
# --------------------------------------------------------------------------------------

TOOL_CYLINDER_RADIUS = 0.035
TOOL_CYLINDER_LENGTH = 0.12


@dataclass(frozen=True, eq=False)
class Tool(_ArrayValue):
    """The tool welded to the flange through the wrist force/torque sensor.

    Everything is expressed in the flange frame {6} (the distal DH frame of link 6).

    Attributes:
        mass: tool mass [kg], >= 0.
        com: tool centre of mass in {6} [m].
        inertia: 3x3 inertia about the tool COM, axes of {6} [kg m^2], symmetric PSD.
            ``None`` (the default) means a solid cylinder of radius 0.035 m and length
            0.12 m along z with the given mass.
        sensor_offset: origin of the F/T sensor frame in {6} [m]; the sensor frame has the
            orientation of {6}.  Default: at the flange.
        tip: tool tip (the contact point) in {6} [m].

    ``Tool(mass=0.0, inertia=np.zeros((3, 3)))`` is "no tool": the arm alone, exactly the
    published parameter set.
    """

    mass: float = 1.0
    com: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.06]))
    inertia: np.ndarray | None = None
    sensor_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tip: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.12]))

    def __post_init__(self) -> None:
        mass = _finite_float("mass", self.mass)
        if mass < 0.0:
            raise ValueError(f"tool mass must be >= 0, got {mass}")
        object.__setattr__(self, "mass", mass)
        inertia = self.inertia
        if inertia is None:
            inertia = cylinder_inertia(mass, TOOL_CYLINDER_RADIUS, TOOL_CYLINDER_LENGTH)
        object.__setattr__(self, "inertia", _inertia_tensor("tool inertia", inertia))
        for name in ("com", "sensor_offset", "tip"):
            object.__setattr__(self, name, frozen_array(f"tool {name}", getattr(self, name), (3,)))


#: The tool the simulator's URDF is generated with (1 kg cylinder, tip 0.12 m out).
DEFAULT_TOOL = Tool()


def cylinder_tool(mass: float, length: float = TOOL_CYLINDER_LENGTH) -> Tool:
    """The rig's tool as a scenario gives it (``plant.tool_mass``, ``plant.tool_length``):
    a solid cylinder of radius 0.035 m along the flange's z axis, from the sensor to the
    tip at its far end. The default length is :data:`DEFAULT_TOOL`'s, number for number."""
    if length == TOOL_CYLINDER_LENGTH:
        return Tool(mass=mass)
    return Tool(mass=mass, com=np.array([0.0, 0.0, length / 2]),
                inertia=cylinder_inertia(mass, TOOL_CYLINDER_RADIUS, length),
                tip=np.array([0.0, 0.0, length]))

#: Named points of the arm: name -> (link index 1..6, offset in that link's DH frame {j}).
#:
#: - ``"tip"``: the tool tip.  Special: the offset is taken from ``Tool.tip`` of the tool
#:   in use (the value here is the default tool's).  With no tool it is the flange.
#: - ``"flange"``: origin of frame {6}, the mounting face where the F/T sensor sits.
#: - ``"wrist"``: the wrist centre, where axes 4, 5 and 6 intersect: the origin of frame
#:   {4} (frames {4}, {5}, {6} share it).  On link 4, but it lies on the joint-4 axis, so
#:   a force there gives the same joint torques as on links 3, 5 or 6.
#: - ``"elbow"``: origin of frame {2}, the far end of the upper arm (link 2) on the
#:   elbow (joint 3) axis.
NAMED_POINTS: dict[str, tuple[int, tuple[float, float, float]]] = {
    "tip": (6, (0.0, 0.0, 0.12)),
    "flange": (6, (0.0, 0.0, 0.0)),
    "wrist": (4, (0.0, 0.0, 0.0)),
    "elbow": (2, (0.0, 0.0, 0.0)),
}

#: The names of the named points, in the order a config error lists them.
POINT_NAMES: tuple[str, ...] = ("tip", "elbow", "wrist", "flange")
assert set(POINT_NAMES) == set(NAMED_POINTS)


# ---- frames of the table ---------------------------------------------------------------

#: The URDF the simulator loads, generated from this table by ``plant/make_urdf.py``
#: into the ``forcerig.plant`` package; the controller's model is built from it too.
URDF_NAME = "puma560.urdf"


def urdf_path() -> Path:
    """Where the URDF of the arm is (package data of ``forcerig.plant``; a file is
    looked up, no module of that package is imported)."""
    plant = importlib.util.find_spec("forcerig.plant")  # found, not imported
    assert plant is not None and plant.origin is not None
    return Path(plant.origin).with_name(URDF_NAME)


def rot_x(angle: float) -> np.ndarray:
    """Rotation matrix about x by ``angle`` rad."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(angle: float) -> np.ndarray:
    """Rotation matrix about z by ``angle`` rad."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def transform(R: np.ndarray, p: Sequence[float]) -> np.ndarray:
    """The 4x4 homogeneous transform of rotation ``R`` and translation ``p``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def dh_fixed_part(link: DHLink) -> np.ndarray:
    """F_j = Tz(d) Tx(a) Rx(alpha): the DH frame {j} in link j's body frame B_j (the
    frame at joint j, turned by q_j), which is how the URDF places its links."""
    return transform(rot_x(link.alpha), (link.a, 0.0, link.d))


def link_inertial_in_body(link: DHLink) -> tuple[np.ndarray, np.ndarray]:
    """(COM, inertia about COM) of a DH link expressed in its body frame B_j."""
    F = dh_fixed_part(link)
    com = F[:3, :3] @ link.com + F[:3, 3]
    inertia = F[:3, :3] @ link.inertia @ F[:3, :3].T
    return com, inertia
