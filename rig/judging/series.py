"""The quantity a row's figure shows against time, as kinds of the rows' catalogue.

Each kind takes a run's log, its scenario and its prediction and gives a
:class:`Series`: the measured quantity the row's claim is about, the theory's steady
value to draw across it, and which second axis helps to read it (the tip's position
along the surface normal for a force, the applied disturbance otherwise).
``rig/judging/plot.py`` draws them; ``rig/judging/rows.py`` says which row uses which.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from forcerig.bus.wire import schema
from forcerig.rig.metrics.logtable import column
from forcerig.rig.scenario import Scenario

if TYPE_CHECKING:  # predicting (which resolves a row) needs no log reader, MCAP or CAN
    from forcerig.rig.metrics.analysis import Log


@dataclass(frozen=True)
class Series:
    """One panel's measured curve and the theory's line."""

    t: np.ndarray  # simulated time, s
    y: np.ndarray  # the measured quantity
    label: str  # its axis label, with the unit
    steady: float  # the theory's value, drawn as a dashed line
    steady_label: str  # what that value is ("steady state", "bound", "f_des")
    twin: str  # the second axis: "position" (tip along n) or "disturbance" (|F| applied)


def _truths(log: Log) -> tuple[list[dict[str, Any]], np.ndarray]:
    truths = log.get(schema.TRUTH)
    # columns, not a Python value a message (a 20-minute run's are 1.2M of them)
    return truths, column(truths, "t", float)


def _force(log: Log, scen: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(t, the contact force along the direction into the surface)."""
    truths, t = _truths(log)
    n = -np.asarray(scen.environment.normal, dtype=float)
    n /= np.linalg.norm(n)
    return t, -column(truths, "f_contact_W", float) @ n


def force(log: Log, scen: Scenario, pred: dict[str, Any]) -> Series:
    """Section V force control: the force on the surface against f_des."""
    t, f = _force(log, scen)
    return Series(t, f, "force on the surface (N)", float(scen.controller.f_des), "f_des",
                  "position")


def contact_force(log: Log, scen: Scenario, pred: dict[str, Any]) -> Series:
    """IV-4, V-1: the force on the surface against the predicted steady contact force."""
    t, f = _force(log, scen)
    target = (pred.get("contact force (5.4), N") or pred.get("contact force, N")
              or scen.controller.f_des)
    return Series(t, f, "force on the surface (N)", float(target), "steady state", "position")


def tip_displacement(log: Log, scen: Scenario, pred: dict[str, Any]) -> Series:
    """Section IV: how far the tip moved from where it started, against the prediction."""
    truths, t = _truths(log)
    tip = column(truths, "tip_W", float)
    key = next(k for k in pred if "displacement" in k or "tip error" in k)
    return Series(t, np.linalg.norm(tip - tip[0], axis=1), "|x_tip - x_tip(0)| (m)",
                  float(np.linalg.norm(pred[key])), "steady state", "disturbance")


def section_iii(log: Log, scen: Scenario, pred: dict[str, Any]) -> Series:
    """Section III: the error the law's claim is about (joint, task, point) or, under a
    sinusoid, the distance from the steady state against the bound (3.11)."""
    truths, t = _truths(log)
    law = scen.controller.law
    if scen.disturbance.kind == "sinusoid":
        p = column(truths, "p_dist_W", float)
        return Series(t, np.linalg.norm(p - np.asarray(pred["point_ss"]), axis=1),
                      "|x_point - x_ss| (m)", float(pred["bound (3.11), linearised"]), "bound",
                      "disturbance")
    if law == "joint_pd":  # the states' own times: a log short of some truths still plots
        states = log.get(schema.STATE)
        q = column(states, "q", float).reshape(-1, len(scen.controller.q_d))
        e = np.linalg.norm(q - np.asarray(scen.controller.q_d), axis=1)
        th = np.asarray(pred["theta_ss (3.5)"])
        return Series(column(states, "t", float), e, "|theta - theta_d| (rad)",
                      float(np.linalg.norm(th - np.asarray(scen.controller.q_d))),
                      "steady state", "disturbance")
    if law == "task_pd":
        x = column(truths, "tip_W", float)
        return Series(t, np.linalg.norm(x - np.asarray(pred["tip_d"]), axis=1),
                      "|x_tip - x_d| (m)", float(np.linalg.norm(pred["dx_ss (3.9b)"])),
                      "steady state", "disturbance")
    p = column(truths, "p_dist_W", float)
    return Series(t, np.linalg.norm(p - np.asarray(pred["point_d"]), axis=1),
                  f"|x_{scen.disturbance.point} - x_d| (m)", float(pred["point_error"]),
                  "steady state", "disturbance")


def tip_error(log: Log, scen: Scenario, pred: dict[str, Any]) -> Series:
    """A free-space law of the user's own: the tip's distance from where q_d puts it."""
    from forcerig.controller.runner import controller_model

    truths, t = _truths(log)
    _, x_d = controller_model(scen).tip_pose(np.asarray(scen.controller.q_d, dtype=float))
    x = column(truths, "tip_W", float).reshape(-1, 3)
    return Series(t, np.linalg.norm(x - x_d, axis=1), "|x_tip - x_d| (m)", 0.0, "x_d",
                  "disturbance")
