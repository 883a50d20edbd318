"""Generate the simulator's URDF of the PUMA 560 from the robot description (forcerig.robot).

Run ``python -m forcerig.plant.make_urdf`` to (re)write ``plant/puma560.urdf`` next to this file;
the generated file is committed so the plant does not need to run this at start-up.
``plant.model.load_arm`` checks that the file still matches the table.

Frames (derivation)
-------------------
Standard DH gives ``T_0_j = A_1 ... A_j`` with
``A_j = Rz(q_j + offset_j) Tz(d_j) Tx(a_j) Rx(alpha_j)``.  A URDF revolute joint turns its
child about the z axis of the joint frame, so the body frame of link j is placed *at
joint j*, i.e. on the z axis of {j-1}::

    B_j = T_0_{j-1} Rz(offset_j) Rz(q_j)          (body frame of link j)
    {j} = B_j  F_j,   F_j = Tz(d_j) Tx(a_j) Rx(alpha_j)   (DH frame {j} seen in B_j)

so joint j's ``<origin>`` in the parent body B_{j-1} is ``F_{j-1} Rz(offset_j)``
(``Rz(offset_1)`` from the base, whose frame is {0} = world), and DART's joint angle is
exactly the DH q_j.  A quantity given in {j} maps into B_j through F_j:

    COM_B   = F_j r_j = (a_j, 0, d_j) + Rx(alpha_j) r_j
    I_B     = Rx(alpha_j) I_j Rx(alpha_j)^T       (about the COM, axes of B_j)

The tool body's frame is the F/T sensor frame: ``{6}`` translated by
``Tool.sensor_offset`` (same orientation), so its inertial is the tool's with the COM
shifted by ``-sensor_offset``.  ``tests/test_model.py`` verifies all of this numerically
against the pure-numpy model.

Link 1 has m = 0 in the published set.  It only ever rotates about the vertical joint-1
axis, so a mass *on that axis* changes neither M(q) nor g(q); the URDF gives it
:data:`LINK1_MASS` there so that DART does not warn about a massless body.

Collision geometry: only a sphere of radius :data:`TIP_RADIUS` at the tool tip (the
plant's contact point).  The links have visual shapes only, so they never collide with
each other or with the environment.
"""

from __future__ import annotations

import argparse
import math
import sys
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from forcerig.robot import (
    DEFAULT_TOOL,
    EFFORT_LIMITS,
    JOINT_LIMITS,
    PUMA560,
    URDF_NAME,
    VELOCITY_LIMITS,
    DHLink,
    Tool,
    dh_fixed_part,
    link_inertial_in_body,
    rot_x,
    rot_z,
    transform,
)

#: Where ``python -m forcerig.plant.make_urdf`` writes the URDF.
URDF_PATH = Path(__file__).resolve().with_name(URDF_NAME)

#: Mass [kg] given to link 1 (0 in the table) on the joint-1 axis; see module docstring.
LINK1_MASS = 1e-3
#: Radius [m] of the tool-tip contact sphere.
TIP_RADIUS = 0.01

ROBOT_NAME = "puma560"
LINK_NAMES = tuple(f"link{j}" for j in range(1, 7))
JOINT_NAMES = tuple(f"joint{j}" for j in range(1, 7))
BASE_LINK = "base"
TOOL_LINK = "tool"
WELD_JOINT = "ft_sensor_joint"


def rpy_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    sp = -float(R[2, 0])
    if abs(sp) > 1.0 - 1e-12:  # gimbal lock: pitch = +-pi/2, choose yaw = 0
        pitch = math.copysign(math.pi / 2, sp)
        roll = math.atan2(math.copysign(1.0, sp) * R[0, 1], R[1, 1])
        yaw = 0.0
    else:
        pitch = math.asin(max(-1.0, min(1.0, sp)))
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    check = rot_z(yaw) @ _rot_y(pitch) @ rot_x(roll)
    if not np.allclose(check, R, atol=1e-12):
        raise AssertionError(f"rpy conversion failed for {R.tolist()}")
    return roll, pitch, yaw


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rotation_z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation taking the z axis onto ``direction`` (unit)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, direction)
    c = float(z @ direction)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else rot_x(math.pi)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


# ---- XML building ----------------------------------------------------------------------


def _fmt(x: float) -> str:
    x = float(x)
    if abs(x) < 1e-15:  # rounding noise of the rotations (e.g. cos(pi/2))
        return "0"
    return repr(x)


def _vec(v: Sequence[float]) -> str:
    return " ".join(_fmt(x) for x in v)


def _origin(parent: ET.Element, T: np.ndarray) -> None:
    ET.SubElement(parent, "origin", xyz=_vec(T[:3, 3]), rpy=_vec(rpy_from_matrix(T[:3, :3])))


def _inertial(parent: ET.Element, mass: float, com: np.ndarray, inertia: np.ndarray) -> None:
    el = ET.SubElement(parent, "inertial")
    ET.SubElement(el, "origin", xyz=_vec(com), rpy="0 0 0")
    ET.SubElement(el, "mass", value=_fmt(mass))
    ET.SubElement(
        el,
        "inertia",
        ixx=_fmt(inertia[0, 0]),
        ixy=_fmt(inertia[0, 1]),
        ixz=_fmt(inertia[0, 2]),
        iyy=_fmt(inertia[1, 1]),
        iyz=_fmt(inertia[1, 2]),
        izz=_fmt(inertia[2, 2]),
    )


def _segment_visual(parent: ET.Element, p0, p1, radius: float) -> None:
    """A visual cylinder from p0 to p1 (body frame), or a sphere if they coincide."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    vis = ET.SubElement(parent, "visual")
    if length < 1e-6:
        _origin(vis, transform(np.eye(3), p0))
        geom = ET.SubElement(vis, "geometry")
        ET.SubElement(geom, "sphere", radius=_fmt(radius))
        return
    _origin(vis, transform(_rotation_z_to((p1 - p0) / length), (p0 + p1) / 2))
    geom = ET.SubElement(vis, "geometry")
    ET.SubElement(geom, "cylinder", radius=_fmt(radius), length=_fmt(length))


def build_urdf(links: Sequence[DHLink] = PUMA560, tool: Tool = DEFAULT_TOOL) -> str:
    """The URDF text of the arm given by ``links`` with ``tool`` behind the F/T sensor."""
    links = tuple(links)
    if len(links) != 6:
        raise ValueError("expected 6 links")
    robot = ET.Element("robot", name=ROBOT_NAME)
    robot.append(
        ET.Comment(
            " Generated by `python -m forcerig.plant.make_urdf` from forcerig.robot.PUMA560 "
            "(Corke & Armstrong-Helouvry 1994, roboticstoolbox DH.Puma560) and the default "
            "Tool. Do not edit by hand. Body frame of link j = DH frame {j-1} turned by q_j. "
        )
    )
    ET.SubElement(robot, "link", name="world")
    base = ET.SubElement(robot, "link", name=BASE_LINK)
    # The base is welded to the world: its inertia never enters the dynamics.
    _inertial(base, 1e-3, np.zeros(3), 1e-6 * np.eye(3))
    d1 = links[0].d
    _segment_visual(base, (0.0, 0.0, 0.0), (0.0, 0.0, max(d1 - 0.15, 0.0)), 0.09)
    j = ET.SubElement(robot, "joint", name="world_joint", type="fixed")
    ET.SubElement(j, "parent", link="world")
    ET.SubElement(j, "child", link=BASE_LINK)
    _origin(j, np.eye(4))

    parent = BASE_LINK
    parent_frame = np.eye(4)  # frame {j-1} in the parent body's frame
    radii = (0.1, 0.07, 0.06, 0.05, 0.045, 0.04)
    for idx, link in enumerate(links):
        name = LINK_NAMES[idx]
        body = ET.SubElement(robot, "link", name=name)
        com, inertia = link_inertial_in_body(link)
        mass = link.mass
        if idx == 0 and mass == 0.0:
            mass = LINK1_MASS
            com = np.array([0.0, 0.0, com[2]])  # keep it on the joint-1 axis
        _inertial(body, mass, com, inertia)
        F = dh_fixed_part(link)
        start = (0.0, 0.0, max(link.d - 0.15, 0.0)) if idx == 0 else (0.0, 0.0, 0.0)
        _segment_visual(body, start, F[:3, 3], radii[idx])

        joint = ET.SubElement(robot, "joint", name=JOINT_NAMES[idx], type="revolute")
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=name)
        _origin(joint, parent_frame @ transform(rot_z(link.offset), (0.0, 0.0, 0.0)))
        ET.SubElement(joint, "axis", xyz="0 0 1")
        lo, hi = JOINT_LIMITS[idx]
        ET.SubElement(
            joint,
            "limit",
            lower=_fmt(lo),
            upper=_fmt(hi),
            effort=_fmt(EFFORT_LIMITS[idx]),
            velocity=_fmt(VELOCITY_LIMITS[idx]),
        )
        parent, parent_frame = name, F

    # The tool, welded to link 6 at the F/T sensor frame.
    tool_el = ET.SubElement(robot, "link", name=TOOL_LINK)
    s = tool.sensor_offset
    _inertial(tool_el, tool.mass, tool.com - s, tool.inertia)
    _segment_visual(tool_el, -s, tool.tip - s, 0.035)
    col = ET.SubElement(tool_el, "collision", name="tip")
    _origin(col, transform(np.eye(3), tool.tip - s))
    ET.SubElement(ET.SubElement(col, "geometry"), "sphere", radius=_fmt(TIP_RADIUS))
    weld = ET.SubElement(robot, "joint", name=WELD_JOINT, type="fixed")
    ET.SubElement(weld, "parent", link=LINK_NAMES[5])
    ET.SubElement(weld, "child", link=TOOL_LINK)
    _origin(weld, parent_frame @ transform(np.eye(3), s))

    ET.indent(robot, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def write_urdf(path: Path = URDF_PATH) -> Path:
    """Write the default URDF to ``path`` and return it."""
    path = Path(path)
    path.write_text(build_urdf(), encoding="utf-8")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=URDF_PATH, help="output path")
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if the file differs from the generated text"
    )
    args = parser.parse_args(argv)
    text = build_urdf()
    if args.check:
        current = args.output.read_text(encoding="utf-8") if args.output.exists() else ""
        if current != text:
            print(f"{args.output} is stale: run python -m forcerig.plant.make_urdf",
                  file=sys.stderr)
            return 1
        return 0
    args.output.write_text(text, encoding="utf-8")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
