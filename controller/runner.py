"""Composes the scenario's law with its state, its model terms and the F/T processing.

:class:`LawRunner` is what the controller process calls once per state: it holds the
law's memory (the impedance generator's pose, the force integral, the F/T tare) and
returns the joint torque. It does no I/O and reads no clock: ``dt`` is passed in, so
a run is replayed by feeding it the same inputs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from forcerig.controller import ftcomp, laws, laws_force
from forcerig.controller.arm_model import ArmModel
from forcerig.controller.config import ControllerSetup
from forcerig.controller.laws_force import ForceGains, ForceState, Impedance, ImpedanceState
from forcerig.robot import Tool

Vec = NDArray[np.float64]

SECTION_III = ("joint_pd", "task_pd", "hybrid")
FORCE_LAWS = ("force_impedance", "force_direct", "force_integral")

Law = Callable[[Vec, Vec], tuple[Vec, Vec]]  # a Section III law: (q, dq) -> (tau, err)


def build_law(scen: ControllerSetup, model: ArmModel) -> Law:
    """The scenario's law as ``(q, dq) -> (tau, err)``, closing over the model terms."""
    c = scen.controller
    s = c.kp_scale
    q_d = np.asarray(c.q_d, dtype=float)
    if c.law == "joint_pd":
        p = laws.JointPD(q_d, s * np.asarray(c.kp), np.asarray(c.kv))
        return lambda q, dq: laws.joint_pd(q, dq, model.gravity(q), p)
    if c.law == "task_pd":
        R_d, x_d = model.tip_pose(q_d)
        pt = laws.TaskPD(R_d, x_d, s * np.asarray(c.kp_task), np.asarray(c.kv_task))

        def task(q: Vec, dq: Vec) -> tuple[Vec, Vec]:
            R, x = model.tip_pose(q)
            return laws.task_pd(R, x, model.point_jacobian(q, "tip"), dq, model.gravity(q), pt)

        return task
    if c.law == "hybrid":
        ph = laws.Hybrid(
            laws.JointPD(q_d, s * np.asarray(c.kp), np.asarray(c.kv)),
            model.point_position(q_d, c.point),
            np.asarray(c.kp1),
            np.asarray(c.kv1),
        )

        def hyb(q: Vec, dq: Vec) -> tuple[Vec, Vec]:
            J1 = model.point_jacobian(q, c.point)[3:, :]
            return laws.hybrid(q, dq, model.gravity(q), model.point_position(q, c.point), J1, ph)

        return hyb
    raise ValueError(f"unknown law {c.law!r}")



def controller_model(scen: ControllerSetup) -> ArmModel:
    """The controller's model of the arm (Pinocchio, from the plant's URDF), with the tool
    it is told it carries; the theories use the same model."""
    return ArmModel(tool=Tool(mass=scen.plant.tool_mass))


@dataclass
class Output:
    """One step's result."""

    tau: Vec
    err: Vec
    status: str = "ok"


class LawRunner:
    """The scenario's law, ready to be stepped."""

    def __init__(self, scen: ControllerSetup, model: ArmModel | None = None) -> None:

        self.scen = scen
        self.model = model or controller_model(scen)
        c = scen.controller
        self.law = c.law
        self.dt = scen.run.dt
        self.q_d = np.asarray(c.q_d, dtype=float)
        self.R_d, self.x_d = self.model.tip_pose(self.q_d)
        self.kp_task = c.kp_scale * np.asarray(c.kp_task)
        self.kv_task = np.asarray(c.kv_task)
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
        self.stateless = build_law(scen, self.model) if self.law in SECTION_III else None
        if self.law == "impedance":
            self.imp = Impedance(np.asarray(c.m_des), np.asarray(c.d_des), np.asarray(c.k_des),
                                 np.asarray(c.f_des_b), np.asarray(c.r_tb))
            self.imp_state = ImpedanceState(np.zeros(6), np.zeros(6))
            self.p_b_ref = self.x_d + self.R_d @ self.imp.r_tb
        if self.law in FORCE_LAWS:
            self.n = -np.asarray(scen.environment.normal, dtype=float)
            self.n /= np.linalg.norm(self.n)
            self.gains = ForceGains(c.f_des, c.d_des_n, c.kp_n, c.kv_n, c.k_f)
            self.force_state = ForceState()
            self.x0_n = float(self.n @ self.x_d)
            # (5.20) and (5.22) act in contact: a position approach along n comes first,
            # until the force reaches switch_force; (5.13) approaches by itself (5.8)
            self.phase = "approach" if self.law != "force_impedance" else "force"
            self.approach = 0.0  # m travelled along n by the approach set point
            self.switch = c.switch_force or c.f_des

    # -- F/T ----------------------------------------------------------------------
    def _sensor_pose(self, q: Vec) -> NDArray[np.float64]:
        return self.model.link_rotation(q, 6)  # S is parallel to the flange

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
    def step(self, q: Vec, dq: Vec) -> Output:
        """The torque for state (q, dq), with the latest F/T reading given to update_ft."""
        if self.stateless is not None:
            tau, err = self.stateless(q, dq)
            return Output(tau, err)
        m = self.model
        m.update(q)  # one forward pass: pose, Jacobian and gravity below are its terms
        R, x = m.tip_pose(q)
        J = m.point_jacobian(q, "tip")
        k = m.gravity(q)
        if self.law == "impedance":
            p_tip = x
            p_b = p_tip + R @ self.imp.r_tb
            f_b = laws_force.wrench_at(self.f_meas, p_tip, p_b)
            self.imp_state = laws_force.impedance_step(self.imp_state, f_b, self.imp, self.dt)
            R_des, x_des = laws_force.desired_tip_pose(self.imp_state, self.R_d, self.p_b_ref,
                                                       self.imp)
            F, dx = laws_force.task_wrench(R, x, J, dq, R_des, x_des, self.kp_task,
                                           self.kv_task)
            F = F + self._compensation()
            return Output(J.T @ F + k, np.concatenate([dx, self.imp_state.x]))
        if self.law == "compensated":
            F, dx = laws_force.task_wrench(R, x, J, dq, self.R_d, self.x_d, self.kp_task,
                                           self.kv_task)
            return Output(J.T @ (F + self._compensation()) + k, dx)
        # Section V: force along n, the task PD in the complement
        if not self.tared:  # hold still until the sensor is tared
            F_pos, dx = laws_force.task_wrench(R, x, J, dq, self.R_d, self.x_d, self.kp_task,
                                               self.kv_task)
            return Output(J.T @ F_pos + k, np.concatenate([dx, [0.0, 0.0]]), "taring")
        f_E = float(self.n @ self.f_meas[3:])
        if self.phase == "approach":
            if f_E >= self.switch:
                self.phase = "force"
            else:
                self.approach += self.scen.controller.approach_speed * self.dt
                F_app, dx = laws_force.task_wrench(R, x, J, dq, self.R_d,
                                                   self.x_d + self.n * self.approach,
                                                   self.kp_task, self.kv_task)
                return Output(J.T @ F_app + k, np.concatenate([dx, [f_E, 0.0]]), "approach")
        F_pos, dx = laws_force.task_wrench(R, x, J, dq, self.R_d, self.x_d, self.kp_task,
                                           self.kv_task)
        x_E = float(self.n @ x) - self.x0_n
        v_E = float(self.n @ (J @ dq)[3:])
        g = self.gains
        self.force_state, F_E = laws_force.normal_force(self.law, self.force_state, f_E, x_E,
                                                        v_E, g, self.dt)
        F = laws_force.select(F_pos, self.n, F_E)
        return Output(J.T @ F + k, np.concatenate([dx, [f_E, F_E]]))

    def _compensation(self) -> Vec:
        """(4.2) with the measured force at the tip. Its torque part is left out: on this
        arm (no motor inertia) it is mostly the tool's own rotational inertia, and
        feeding it back would cancel most of the wrist's inertia."""
        c = self.scen.controller
        if c.compensation == "none":
            return np.zeros(6)
        f = np.concatenate([np.zeros(3), self.f_meas[3:]])
        if c.compensation == "exact":
            return laws_force.force_compensation(f)
        return laws_force.force_compensation(f, c.comp_scale, np.asarray(c.comp_bias))
