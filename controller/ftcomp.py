"""What an F/T reading needs before it means anything: tare and tool-weight compensation.

The sensor measures the wrench the tool exerts on the flange, in the sensor frame S:
its own weight (which turns with the wrist), any external force on the tool, and a
bias. The controller tares once, in free space and at rest (the offset is the reading
minus the tool's weight at that orientation), and from then on subtracts the offset
and the tool's weight at the current orientation: what is left is the external wrench.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]

G_W = np.array([0.0, 0.0, -9.81])
_G_W = tuple(G_W.tolist())


@dataclass(frozen=True)
class ToolLoad:
    """The tool behind the sensor: mass and centre of mass in S (m)."""

    mass: float
    com_S: Vec


def weight_wrench_S(tool: ToolLoad, R_W_S: Mat) -> Vec:
    """The wrench of the tool's weight on the flange, about the sensor, in S.

    In plain floats, as :func:`arm_force_at_tip_W`: on 3-vectors numpy's calls were most
    of the cost (the F/T update took ~27 us a reading, ~6 in floats). f_S = R^T (m g_W).
    """
    m = tool.mass
    g0, g1, g2 = m * _G_W[0], m * _G_W[1], m * _G_W[2]
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = R_W_S.tolist()
    f0, f1, f2 = a0 * g0 + b0 * g1 + c0 * g2, a1 * g0 + b1 * g1 + c1 * g2, \
        a2 * g0 + b2 * g1 + c2 * g2
    c0, c1, c2 = tool.com_S.tolist()
    return np.array([c1 * f2 - c2 * f1, c2 * f0 - c0 * f2, c0 * f1 - c1 * f0, f0, f1, f2])


def tare_offset(reading_S: Vec, tool: ToolLoad, R_W_S: Mat) -> Vec:
    """The offset to subtract: the reading at rest in free space minus the tool's weight."""
    return reading_S - weight_wrench_S(tool, R_W_S)


def external_wrench_S(reading_S: Vec, offset_S: Vec, tool: ToolLoad, R_W_S: Mat) -> Vec:
    """The external wrench on the tool, about the sensor, in S (reading - offset - weight)."""
    return reading_S - offset_S - weight_wrench_S(tool, R_W_S)


def arm_force_at_tip_W(ext_S: Vec, R_W_S: Mat, r_S_tip_S: Vec) -> Vec:
    """The wrench the arm exerts at the tip, world [torque; force] (paper's f).

    The external wrench on the tool about the sensor is moved to the tip and negated
    (action and reaction): f = -(F_ext).
    """
    m0, m1, m2, f0, f1, f2 = ext_S.tolist()
    r0, r1, r2 = r_S_tip_S.tolist()
    t0 = m0 - (r1 * f2 - r2 * f1)  # torque about the tip, S
    t1 = m1 - (r2 * f0 - r0 * f2)
    t2 = m2 - (r0 * f1 - r1 * f0)
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = R_W_S.tolist()
    return np.array([-(a0 * t0 + a1 * t1 + a2 * t2), -(b0 * t0 + b1 * t1 + b2 * t2),
                     -(c0 * t0 + c1 * t1 + c2 * t2), -(a0 * f0 + a1 * f1 + a2 * f2),
                     -(b0 * f0 + b1 * f1 + b2 * f2), -(c0 * f0 + c1 * f1 + c2 * f2)])
