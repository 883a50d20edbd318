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

from forcerig.controller.laws import cross3

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]

G_W = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class ToolLoad:
    """The tool behind the sensor: mass and centre of mass in S (m)."""

    mass: float
    com_S: Vec


def weight_wrench_S(tool: ToolLoad, R_W_S: Mat) -> Vec:
    """The wrench of the tool's weight on the flange, about the sensor, in S."""
    f_S = R_W_S.T @ (tool.mass * G_W)
    return np.concatenate([cross3(tool.com_S, f_S), f_S])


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
    F_S = ext_S[3:]
    tau_tip_S = ext_S[:3] - cross3(r_S_tip_S, F_S)
    return -np.concatenate([R_W_S @ tau_tip_S, R_W_S @ F_S])
