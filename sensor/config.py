"""The wrist F/T sensor's configuration: rate, noise, bias, filter, tare.

A typed section (``bus.config.Config``) that the scenario (``rig/scenario.py``) composes
and validates on load.
"""

from __future__ import annotations

from typing import Annotated, Protocol

from forcerig.bus.config import NONNEGATIVE, POSITIVE, Config, NodeSetup, Vec6, zeros


class SensorCfg(Config, frozen=True):
    """The wrist F/T sensor model."""

    rate_hz: Annotated[float, POSITIVE] = 1000.0  # sample rate (a divisor of the plant rate)
    noise_force: Annotated[float, NONNEGATIVE] = 0.05  # N, std of white noise on each force axis
    noise_torque: Annotated[float, NONNEGATIVE] = 0.002  # N m, std on each torque axis
    bias: Vec6 = zeros(6)  # [N m; N] offset of the raw reading
    cutoff_hz: Annotated[float, NONNEGATIVE] = 0.0  # first-order low-pass; 0 = none
    tare_at_start: bool = False  # tare once before the run (removes tool weight and bias)


class SensorSetup(NodeSetup, Protocol):
    """What the sensor reads of a scenario."""

    @property
    def sensor(self) -> SensorCfg: ...
