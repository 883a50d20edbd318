"""External disturbance forces (the unmodeled f of Section III) as pure functions of time."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from forcerig.plant.config import DisturbanceCfg


def disturbance_force(cfg: DisturbanceCfg, t: float) -> NDArray[np.float64]:
    """The external force on the arm at time ``t`` (world frame, N).

    constant: F; step: F after t_on; ramp: F rising linearly from t_on over ramp_time;
    sinusoid: offset + F sin(2 pi freq (t - t_on)) after t_on; pulse: F on [t_on, t_off).
    """
    F = np.asarray(cfg.force, dtype=float)
    kind = cfg.kind
    if kind == "none":
        return np.zeros(3)
    if kind == "constant":
        return F.copy()
    if kind == "step":
        return F.copy() if t >= cfg.t_on else np.zeros(3)
    if kind == "ramp":
        return F * float(np.clip((t - cfg.t_on) / cfg.ramp_time, 0.0, 1.0))
    if kind == "sinusoid":
        if t < cfg.t_on:
            return np.zeros(3)
        return np.asarray(cfg.offset, dtype=float) + F * math.sin(
            2.0 * math.pi * cfg.freq * (t - cfg.t_on)
        )
    if kind == "pulse":
        return F.copy() if cfg.t_on <= t < cfg.t_off else np.zeros(3)
    raise ValueError(f"unknown disturbance kind {kind!r}")
