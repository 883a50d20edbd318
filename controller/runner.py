"""Composes the scenario's law with the F/T processing: what the controller calls per state.

:class:`LawRunner` is what the controller process calls once per state: it holds the F/T
tare and the arm's measured wrench, and steps the law the scenario names (the law book,
``controller.lawbook``: the paper's laws and the user's own), which holds its own memory
(the impedance generator's pose, the force integral). It does no I/O and reads no clock:
``dt`` is passed in, so a run is replayed by feeding it the same inputs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from forcerig.arm import arm_of
from forcerig.controller import ftcomp, lawbook
from forcerig.controller.arm_model import ArmModel
from forcerig.controller.config import ControllerSetup
from forcerig.controller.lawbook import LawContext, LawInput, LawOutput
from forcerig.controller.lawbook import find as lawfind
from forcerig.robot import cylinder_tool

Vec = NDArray[np.float64]


def controller_model(scen: ControllerSetup) -> ArmModel:
    """The controller's model of the arm (Pinocchio, from the plant's URDF), with the tool
    it is told it carries; the theories use the same model."""
    return ArmModel(tool=cylinder_tool(scen.plant.tool_mass, scen.plant.tool_length),
                    spec=arm_of(scen.plant))


def law_context(scen: ControllerSetup, model: ArmModel) -> LawContext:
    """What the scenario's law is built with."""
    n = -np.asarray(scen.environment.normal, dtype=float)
    norm = np.linalg.norm(n)
    return LawContext(scen, model, scen.run.dt, n / norm if norm > 0 else n)


class LawRunner:
    """The scenario's law, ready to be stepped."""

    def __init__(self, scen: ControllerSetup, model: ArmModel | None = None) -> None:
        self.scen = scen
        self.model = model or controller_model(scen)
        c = scen.controller
        self.law_name = c.law
        self.law = lawfind.build(c.law, c.params, law_context(scen, self.model))
        tool = self.model.tool
        self.tool = ftcomp.ToolLoad(tool.mass if tool else 0.0,
                                    np.asarray(tool.com if tool else np.zeros(3)) -
                                    np.asarray(tool.sensor_offset if tool else np.zeros(3)))
        self.r_S_tip = (np.asarray(tool.tip) - np.asarray(tool.sensor_offset)) if tool \
            else np.zeros(3)
        self.offset: Vec | None = None if c.ft_tare else np.zeros(6)
        self.tare_window = c.ft_tare_window
        self._tare_sum = np.zeros(6)
        self._tare_n = 0
        self._ft_count = 0
        self.f_meas = np.zeros(6)  # the arm's wrench at the tip, world (paper's f)

    # -- F/T ----------------------------------------------------------------------
    def _sensor_pose(self, q: Vec) -> NDArray[np.float64]:
        return self.model.flange_rotation(q)  # S is parallel to the flange

    @property
    def tared(self) -> bool:
        """The F/T offset is known (force laws act only from then on)."""
        return self.offset is not None

    def update_ft(self, q: Vec, wrench_S: Vec) -> None:
        """A fresh F/T reading: part of the tare window at start, then the arm's wrench.

        The tare averages the offset (reading minus the tool's weight at the current
        orientation) over ``ft_tare_window`` samples at rest; the first samples are
        skipped (the plant's first state has no dynamics behind it yet).
        """
        R = self._sensor_pose(q)
        self._ft_count += 1
        if self.offset is None:
            lo, hi = self.tare_window
            if lo <= self._ft_count <= hi:
                self._tare_sum += ftcomp.tare_offset(wrench_S, self.tool, R)
                self._tare_n += 1
            if self._ft_count >= hi and self._tare_n:
                self.offset = self._tare_sum / self._tare_n
            return
        ext = ftcomp.external_wrench_S(wrench_S, self.offset, self.tool, R)
        self.f_meas = ftcomp.arm_force_at_tip_W(ext, R, self.r_S_tip)

    # -- the law -------------------------------------------------------------------
    def step(self, q: Vec, dq: Vec, step: int = 0) -> LawOutput:
        """The torque for state (q, dq) of plant step ``step``, with the latest F/T reading
        given to update_ft; a LawError names the law when it fails its contract."""
        x = LawInput(step, step * self.scen.run.dt, q, dq, self.f_meas, self.tared)
        return lawbook.checked(self.law, self.law_name, x)
