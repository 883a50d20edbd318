"""PI force control along the surface normal, position control (the task PD) across it.

    F_E = f_des - k_p (f - f_des) - k_i * integral(f - f_des) dt

With k_i = 0 it is the paper's direct force feedback (5.20), with k_p = 0 its integral
feedback (5.22). Like those, it first approaches the surface under position control
until the force reaches ``controller.switch_force`` (or f_des).

The rig gives the law its parameters (``[controller.params]``, the Config below), the
controller's model of the arm, and per state the joints and the measured wrench at the
tip; the law returns the joint torque. Its theory is the loop on a rigid surface
(``environment.kind = "wall"``), where the force of one step is the command of the step
``d`` samples earlier; on a compliant surface it gives none, and the rig judges the run
by what it measured alone.
"""

from __future__ import annotations

from typing import Annotated, Any

import msgspec
import numpy as np

from forcerig.controller.lawbook import ControlLaw, LawContext, LawInput, LawOutput
from forcerig.controller.section3.laws import task_wrench
from forcerig.controller.section5.laws import select


class PIForceParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The gains of the PI force law (``[controller.params]``)."""

    k_p: Annotated[float, msgspec.Meta(ge=0)] = 0.5  # unitless: the direct part
    k_i: Annotated[float, msgspec.Meta(ge=0)] = 20.0  # 1/s: the integral part


class PIForce(ControlLaw):
    """PI force feedback along n, the task PD of (3.3b) in its complement."""

    name = "pi_force"
    Config = PIForceParams
    contact = True  # it controls a contact force: the rig needs a surface, judges f -> f_des

    def __init__(self, params: PIForceParams, ctx: LawContext) -> None:
        super().__init__(params, ctx)
        c = ctx.scen.controller  # the scenario's [controller]: q_d, the task gains, f_des
        self.R_d, self.x_d = ctx.model.tip_pose(np.asarray(c.q_d, dtype=float))
        self.kp_task = c.kp_scale * np.asarray(c.kp_task)
        self.kv_task = np.asarray(c.kv_task)
        self.f_des = c.f_des
        self.switch = c.switch_force or c.f_des
        self.speed = c.approach_speed
        self.approach = 0.0  # m the set point has moved along n
        self.in_contact = False
        self.integral = 0.0  # N s

    def step(self, x: LawInput) -> LawOutput:
        m, n, dt = self.ctx.model, self.ctx.normal, self.ctx.dt
        m.update(x.q)
        R, p = m.tip_pose(x.q)
        J = m.point_jacobian(x.q, "tip")
        k = m.gravity(x.q)
        f = float(n @ x.f_tip[3:])  # the force the arm exerts along n
        if not self.in_contact:
            if x.tared and f >= self.switch:
                self.in_contact = True
            else:  # hold still until tared, then move the set point onto the surface
                if x.tared:
                    self.approach += self.speed * dt
                F, dx = task_wrench(R, p, J, x.dq, self.R_d, self.x_d + n * self.approach,
                                    self.kp_task, self.kv_task)
                return LawOutput(J.T @ F + k, np.concatenate([dx, [f, 0.0]]), "approach")
        F_pos, dx = task_wrench(R, p, J, x.dq, self.R_d, self.x_d, self.kp_task, self.kv_task)
        e = f - self.f_des
        self.integral += dt * e
        F_E = self.f_des - self.params.k_p * e - self.params.k_i * self.integral
        return LawOutput(J.T @ select(F_pos, n, F_E) + k, np.concatenate([dx, [f, F_E]]))

    @classmethod
    def theory(cls, params: PIForceParams, scen: Any) -> dict[str, Any] | None:
        """The loop on a rigid surface: with e = f - f_des, g = k_i dt and d samples of
        loop delay, e_{k+1} = -k_p e_{k-d} - g sum_{j <= k-d} e_j, whose characteristic
        polynomial is z^(d+1) (z - 1) + k_p (z - 1) + g z. Stable when its roots are all
        inside the unit circle. None on a compliant surface (no model here)."""
        from forcerig.rig.scenario import loop_delay_steps

        if scen.environment.kind != "wall":
            return None
        d = loop_delay_steps(scen)
        g = params.k_i * scen.run.dt
        poly = np.zeros(d + 3)
        poly[0], poly[1] = 1.0, -1.0  # z^(d+2) - z^(d+1)
        poly[-2] += params.k_p + g  # + (k_p + g) z
        poly[-1] -= params.k_p  # - k_p
        radius = float(np.max(np.abs(np.roots(poly))))
        return {"stable": radius < 1.0, "spectral radius, rigid surface": radius,
                "delay, samples": d}
