"""The paper's laws, registered in the law book (``controller.lawbook``) by their names.

Each is a :class:`~forcerig.controller.lawbook.ControlLaw` over the pure functions of
``controller.section3.laws``, ``section4.laws`` and ``section5.laws``; its gains are the
keys of the scenario's ``[controller]`` section itself (``ControllerCfg``), so it takes no
``[controller.params]``. What the theory predicts of them is the rig's catalogue of the
paper's claims (``rig/judging/rows.py``), which judges each row.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from forcerig.controller.arm_model import ArmModel
from forcerig.controller.config import ControllerSetup
from forcerig.controller.lawbook import ControlLaw, LawContext, LawInput, LawOutput, register
from forcerig.controller.section3 import laws as laws3
from forcerig.controller.section4 import laws as laws4
from forcerig.controller.section4.laws import Impedance, ImpedanceState
from forcerig.controller.section5 import laws as laws5
from forcerig.controller.section5.laws import ForceGains, ForceState

Vec = np.ndarray
#: a Section III law as the theory linearises it: (q, dq) -> (tau, err)
StatelessLaw = Callable[[Vec, Vec], tuple[Vec, Vec]]


def build_law(scen: ControllerSetup, model: ArmModel) -> StatelessLaw:
    """A Section III law as ``(q, dq) -> (tau, err)``, closing over the model terms (the
    form the theory linearises: ``controller.section3.theory.linearise``)."""
    c = scen.controller
    s = c.kp_scale
    q_d = np.asarray(c.q_d, dtype=float)
    if c.law == "joint_pd":
        p = laws3.JointPD(q_d, s * np.asarray(c.kp), np.asarray(c.kv))
        return lambda q, dq: laws3.joint_pd(q, dq, model.gravity(q), p)
    if c.law == "task_pd":
        R_d, x_d = model.tip_pose(q_d)
        pt = laws3.TaskPD(R_d, x_d, s * np.asarray(c.kp_task), np.asarray(c.kv_task))

        def task(q: Vec, dq: Vec) -> tuple[Vec, Vec]:
            R, x = model.tip_pose(q)
            J = model.point_jacobian(q, "tip")
            tau, err = laws3.task_pd(R, x, J, dq, model.gravity(q), pt)
            if model.n > 6:  # a redundant arm: its self-motion damped
                tau = tau + laws3.null_space_damping(J, dq, c.kv_null)
            return tau, err

        return task
    if c.law == "hybrid":
        ph = laws3.Hybrid(
            laws3.JointPD(q_d, s * np.asarray(c.kp), np.asarray(c.kv)),
            model.point_position(q_d, c.point),
            np.asarray(c.kp1),
            np.asarray(c.kv1),
        )

        def hyb(q: Vec, dq: Vec) -> tuple[Vec, Vec]:
            J1 = model.point_jacobian(q, c.point)[3:, :]
            return laws3.hybrid(q, dq, model.gravity(q), model.point_position(q, c.point), J1, ph)

        return hyb
    raise ValueError(f"{c.law!r} is not a Section III law")


class _SectionIII(ControlLaw):
    """A Section III law: a function of the state alone (no memory, no force reading)."""

    def __init__(self, params: Any, ctx: LawContext) -> None:
        super().__init__(params, ctx)
        self._law = build_law(ctx.scen, ctx.model)

    def step(self, x: LawInput) -> LawOutput:
        tau, err = self._law(x.q, x.dq)
        return LawOutput(tau, err)


@register
class JointPD(_SectionIII):
    """Joint PD + gravity."""

    name = "joint_pd"
    equation = "(3.3a)"


@register
class TaskPD(_SectionIII):
    """Task-space PD + gravity at the tool tip."""

    name = "task_pd"
    equation = "(3.3b)"


@register
class Hybrid(_SectionIII):
    """Joint PD + PD at the point of disturbance."""

    name = "hybrid"
    equation = "(3.10)"


class _TaskSpace(ControlLaw):
    """A law over the task PD of (3.3b): the desired pose at q_d and the task gains."""

    def __init__(self, params: Any, ctx: LawContext) -> None:
        super().__init__(params, ctx)
        c = ctx.scen.controller
        self.dt = ctx.dt
        self.R_d, self.x_d = ctx.model.tip_pose(np.asarray(c.q_d, dtype=float))
        self.kp_task = c.kp_scale * np.asarray(c.kp_task)
        self.kv_task = np.asarray(c.kv_task)

    def _terms(self, x: LawInput) -> tuple[Vec, Vec, Vec, Vec]:
        """(R, p, J, k) at the state; on an arm of more than six joints k carries the
        damping of its self-motion (``controller.kv_null``), which every torque
        J^T F + k of these laws then has."""
        m = self.ctx.model
        m.update(x.q)  # one forward pass: pose, Jacobian and gravity below are its terms
        R, p = m.tip_pose(x.q)
        J, k = m.point_jacobian(x.q, "tip"), m.gravity(x.q)
        if m.n > 6:
            k = k + laws3.null_space_damping(J, x.dq, self.ctx.scen.controller.kv_null)
        return R, p, J, k

    def _compensation(self, f_tip: Vec) -> Vec:
        """(4.2) with the measured force at the tip. Its torque part is left out: on this
        arm (no motor inertia) it is mostly the tool's own rotational inertia, and
        feeding it back would cancel most of the wrist's inertia."""
        c = self.ctx.scen.controller
        if c.compensation == "none":
            return np.zeros(6)
        f = np.concatenate([np.zeros(3), f_tip[3:]])
        if c.compensation == "exact":
            return laws4.force_compensation(f)
        return laws4.force_compensation(f, c.comp_scale, np.asarray(c.comp_bias))


@register
class ImpedanceLaw(_TaskSpace):
    """The desired-impedance trajectory generator feeding the task PD, with (4.2)."""

    name = "impedance"
    equation = "(4.1)"

    def __init__(self, params: Any, ctx: LawContext) -> None:
        super().__init__(params, ctx)
        c = ctx.scen.controller
        self.imp = Impedance(np.asarray(c.m_des), np.asarray(c.d_des), np.asarray(c.k_des),
                             np.asarray(c.f_des_b), np.asarray(c.r_tb))
        self.state = ImpedanceState(np.zeros(6), np.zeros(6))
        self.p_b_ref = self.x_d + self.R_d @ self.imp.r_tb

    def step(self, x: LawInput) -> LawOutput:
        R, p_tip, J, k = self._terms(x)
        p_b = p_tip + R @ self.imp.r_tb
        f_b = laws4.wrench_at(x.f_tip, p_tip, p_b)
        self.state = laws4.impedance_step(self.state, f_b, self.imp, self.dt)
        R_des, x_des = laws4.desired_tip_pose(self.state, self.R_d, self.p_b_ref, self.imp)
        F, dx = laws3.task_wrench(R, p_tip, J, x.dq, R_des, x_des, self.kp_task,
                                  self.kv_task)
        F = F + self._compensation(x.f_tip)
        return LawOutput(J.T @ F + k, np.concatenate([dx, self.state.x]))


@register
class Compensated(_TaskSpace):
    """The task PD with force compensation alone."""

    name = "compensated"
    equation = "(4.2)"

    def step(self, x: LawInput) -> LawOutput:
        R, p, J, k = self._terms(x)
        F, dx = laws3.task_wrench(R, p, J, x.dq, self.R_d, self.x_d, self.kp_task,
                                  self.kv_task)
        return LawOutput(J.T @ (F + self._compensation(x.f_tip)) + k, dx)


class _ForceAlongNormal(_TaskSpace):
    """Section V: force along n = -environment.normal, the task PD in its complement."""

    contact = True

    def __init__(self, params: Any, ctx: LawContext) -> None:
        super().__init__(params, ctx)
        c = ctx.scen.controller
        self.n = ctx.normal
        self.gains = ForceGains(c.f_des, c.d_des_n, c.kp_n, c.kv_n, c.k_f)
        self.force_state = ForceState()
        self.x0_n = float(self.n @ self.x_d)
        # (5.20) and (5.22) act in contact: a position approach along n comes first,
        # until the force reaches switch_force; (5.13) approaches by itself (5.8)
        self.phase = "approach" if self.name != "force_impedance" else "force"
        self.approach = 0.0  # m travelled along n by the approach set point
        self.switch = c.switch_force or c.f_des
        self.approach_speed = c.approach_speed

    def step(self, x: LawInput) -> LawOutput:
        R, p, J, k = self._terms(x)
        dq = x.dq
        if not x.tared:  # hold still until the sensor is tared
            F_pos, dx = laws3.task_wrench(R, p, J, dq, self.R_d, self.x_d, self.kp_task,
                                          self.kv_task)
            return LawOutput(J.T @ F_pos + k, np.concatenate([dx, [0.0, 0.0]]), "taring")
        f_E = float(self.n @ x.f_tip[3:])
        if self.phase == "approach":
            if f_E >= self.switch:
                self.phase = "force"
            else:
                self.approach += self.approach_speed * self.dt
                F_app, dx = laws3.task_wrench(R, p, J, dq, self.R_d,
                                              self.x_d + self.n * self.approach,
                                              self.kp_task, self.kv_task)
                return LawOutput(J.T @ F_app + k, np.concatenate([dx, [f_E, 0.0]]), "approach")
        F_pos, dx = laws3.task_wrench(R, p, J, dq, self.R_d, self.x_d, self.kp_task,
                                      self.kv_task)
        x_E = float(self.n @ p) - self.x0_n
        v_E = float(self.n @ (J @ dq)[3:])
        self.force_state, F_E = laws5.normal_force(self.name, self.force_state, f_E, x_E,
                                                   v_E, self.gains, self.dt)
        F = laws5.select(F_pos, self.n, F_E)
        return LawOutput(J.T @ F + k, np.concatenate([dx, [f_E, F_E]]))


@register
class ForceImpedance(_ForceAlongNormal):
    """Impedance force control with M_des = 0 along n."""

    name = "force_impedance"
    equation = "(5.13)"


@register
class ForceDirect(_ForceAlongNormal):
    """Direct force feedback along n."""

    name = "force_direct"
    equation = "(5.20)"


@register
class ForceIntegral(_ForceAlongNormal):
    """Integral force feedback along n."""

    name = "force_integral"
    equation = "(5.22)"
