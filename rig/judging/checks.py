"""One check of theory against measurement, and the facts of a scenario checks need.

The lowest layer of the judging: ``check`` makes a verdict from a predicted and a
measured value with its tolerance, ``verdict`` one without a number; ``steady_force``
are what both Section III (``rig/judging/section3.py``) and Sections IV-V
(``rig/judging/claims.py``) read.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from forcerig.rig.judging.results import Check
from forcerig.rig.scenario import Scenario


def steady_force(scen: Scenario) -> np.ndarray:
    """The disturbance force the arm feels at the end of the run (its mean for a sinusoid)."""
    d = scen.disturbance
    end = scen.run.duration
    F = np.asarray(d.force, dtype=float)
    if d.kind == "none":
        return np.zeros(3)
    if d.kind == "sinusoid":
        return np.asarray(d.offset, dtype=float)
    if d.kind == "pulse":
        return F if d.t_on <= end < d.t_off else np.zeros(3)
    if d.kind == "step":
        return F if end >= d.t_on else np.zeros(3)
    return F


def check(quantity: str, predicted: Any, measured: Any, error: float, tol: float,
          unit: str = "") -> Check:
    """A verdict of a measured against a predicted value: agrees if ``error <= tol``."""
    ok = bool(math.isfinite(error) and error <= tol)
    return Check(quantity=quantity, predicted=predicted, measured=measured, error=error,
                 tol=tol, unit=unit, verdict="agrees" if ok else "DISAGREES")


def verdict(quantity: str, predicted: Any, measured: Any, ok: bool) -> Check:
    """A verdict with no number to hold against a tolerance (a class, a count, an order)."""
    return Check(quantity=quantity, predicted=predicted, measured=measured,
                 error=0.0 if ok else 1.0, tol=0.0, verdict="agrees" if ok else "DISAGREES")


