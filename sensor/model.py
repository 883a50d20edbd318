"""The F/T sensor as a pure model: true wrench in, counts out.

``measure(state, wrench_true_S, noise, params, dt)`` does no I/O, reads no clock and
draws no random numbers: the caller passes the noise as unit-variance draws (e.g.
``rng.standard_normal(6)`` from a seeded generator), so the same inputs always give the
same counts and tests fix inputs and check one output.

Order of operations per sample, and why:

1. ``raw = true + bias + noise_std * noise``: bias (a constant offset of the unloaded
   gauges) and noise belong to the transducer and its electronics, before any processing.
2. Clip ``raw`` to the transducer range (the int16 range of the un-tared reading,
   +-512 N / +-32.767 N m by default) and flag saturation: gauges saturate on the raw
   load, and taring shifts the reading, not the range.
3. First-order low-pass (the firmware filter), discretised exactly for a
   sample-and-hold input: ``y += a (raw - y)``, ``a = 1 - exp(-2 pi f_c dt)``, so a step
   reaches 1 - 1/e after tau = 1 / (2 pi f_c). The filter starts at the first sample
   (no transient from zero that would look like a load step).
4. Subtract the tare offset. It is taken from the *filtered* value, after the filter, so
   a tare reads zero from the next sample on, with no filter transient, and the offset
   itself is quiet (it holds the filtered noise of the tare instant, as on a real sensor).
5. Quantise to counts (round to nearest) and clip to int16, flagging saturation: counts
   are what goes on the wire.

Wrench vectors are [Tx, Ty, Tz, Fx, Fy, Fz] ([N m; N]) in the sensor frame S.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from forcerig.errors import ConfigError
from forcerig.sensor.protocol import (
    COUNTS_PER_FORCE,
    COUNTS_PER_TORQUE,
    INT16_MAX,
    INT16_MIN,
    STATUS_FAULT,
    STATUS_SATURATED,
    STATUS_TARED,
)

__all__ = ["SensorParams", "SensorState", "clear_tare", "measure", "tare"]

_ZERO6: Final = (0.0,) * 6


def _err(name: str, why: str, value: object) -> ConfigError:
    return ConfigError(f"{why}, got {value!r}", key=f"SensorParams.{name}")


def _finite(name: str, value: object, *, positive: bool = False) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise _err(name, "must be a number", value) from None
    if not math.isfinite(x):
        raise _err(name, "must be finite", value)
    if positive and x <= 0:
        raise _err(name, "must be > 0", value)
    if not positive and x < 0:
        raise _err(name, "must be >= 0", value)
    return x


def _frozen6(value: Sequence[float] | np.ndarray, what: str) -> np.ndarray:
    a = np.array(value, dtype=float)  # a copy, so the caller cannot mutate it later
    if a.shape != (6,):
        raise ConfigError(f"must have shape (6,) [Tx, Ty, Tz, Fx, Fy, Fz], got {a.shape}", key=what)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class SensorParams:
    """What the sensor is (validated on construction; errors name the field)."""

    rate_hz: float
    """Sample rate, Hz (> 0); the sensor loop paces itself with it."""
    noise_std_force: float = 0.0
    """Standard deviation of the white noise on each force component, N (>= 0)."""
    noise_std_torque: float = 0.0
    """Standard deviation of the white noise on each torque component, N m (>= 0)."""
    bias: tuple[float, ...] = _ZERO6
    """Constant offset of the raw reading, (6,) [N m; N] (what a tare removes)."""
    cutoff_hz: float | None = None
    """First-order low-pass cutoff, Hz; 0 or None = no filter."""
    counts_per_force: float = COUNTS_PER_FORCE
    """Counts per N on the wire (default from the DBC, 64)."""
    counts_per_torque: float = COUNTS_PER_TORQUE
    """Counts per N m on the wire (default from the DBC, 1000)."""
    # Derived (6,) vectors, computed once: measure() runs at the sample rate.
    _vectors: tuple[np.ndarray, ...] = field(init=False, repr=False, compare=False, hash=False)
    # The same as tuples of floats: measure()'s per-sample arithmetic, in plain floats
    _floats: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False,
                                                   hash=False)

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "rate_hz", _finite("rate_hz", self.rate_hz, positive=True))
        put(self, "noise_std_force", _finite("noise_std_force", self.noise_std_force))
        put(self, "noise_std_torque", _finite("noise_std_torque", self.noise_std_torque))
        try:
            bias = tuple(float(b) for b in self.bias)
        except (TypeError, ValueError):
            raise _err("bias", "must be 6 numbers [Tx, Ty, Tz, Fx, Fy, Fz]", self.bias) from None
        if len(bias) != 6 or not all(math.isfinite(b) for b in bias):
            raise _err("bias", "must be 6 finite numbers [Tx, Ty, Tz, Fx, Fy, Fz]", self.bias)
        put(self, "bias", bias)
        cutoff = self.cutoff_hz
        put(self, "cutoff_hz", None if cutoff is None else _finite("cutoff_hz", cutoff) or None)
        for name in ("counts_per_force", "counts_per_torque"):
            put(self, name, _finite(name, getattr(self, name), positive=True))
        cpu = np.array([self.counts_per_torque] * 3 + [self.counts_per_force] * 3)
        std = np.array([self.noise_std_torque] * 3 + [self.noise_std_force] * 3)
        vectors = (np.array(bias), std, cpu, 1.0 / cpu, INT16_MIN / cpu, INT16_MAX / cpu)
        for v in vectors:
            v.setflags(write=False)
        put(self, "_vectors", vectors)
        put(self, "_floats", tuple(tuple(v.tolist()) for v in vectors))

    @property
    def period_s(self) -> float:
        """Nominal sample period 1 / rate_hz, s."""
        return 1.0 / self.rate_hz

    @property
    def noise_std(self) -> np.ndarray:
        """(6,) noise standard deviation per component, [N m; N] (read-only)."""
        return self._vectors[1]

    @property
    def counts_per_unit(self) -> np.ndarray:
        """(6,) counts per unit per component, [1/(N m); 1/N] (read-only)."""
        return self._vectors[2]

    def filter_gain(self, dt: float) -> float:
        """Low-pass gain a for a step of dt s: 1 - exp(-2 pi f_c dt); 1 = no filter."""
        if self.cutoff_hz is None:
            return 1.0
        return -math.expm1(-2.0 * math.pi * self.cutoff_hz * dt)


@dataclass(frozen=True, slots=True, eq=False)
class SensorState:
    """What the sensor remembers between samples. Arrays are read-only copies."""

    filtered: np.ndarray | None = None
    """(6,) low-pass output before tare, [N m; N]; None before the first sample."""
    tare_offset: np.ndarray = field(default_factory=lambda: np.zeros(6))
    """(6,) subtracted from the filtered value while tared, [N m; N]."""
    tared: bool = False
    """A tare offset is in effect (status bit 2)."""
    tare_pending: bool = False
    """tare() came before any sample: the next sample sets the offset."""

    def __post_init__(self) -> None:
        if self.filtered is not None:
            object.__setattr__(self, "filtered", _frozen6(self.filtered, "SensorState.filtered"))
        object.__setattr__(
            self, "tare_offset", _frozen6(self.tare_offset, "SensorState.tare_offset")
        )


def _state(filtered: np.ndarray, tare_offset: np.ndarray, tared: bool) -> SensorState:
    """A SensorState from arrays that measure() made itself (fresh, shape (6,)): frozen
    in place instead of validated and copied again, once per sample."""
    filtered.setflags(write=False)
    st = object.__new__(SensorState)
    for name, value in (("filtered", filtered), ("tare_offset", tare_offset),
                        ("tared", tared), ("tare_pending", False)):
        object.__setattr__(st, name, value)
    return st


def tare(state: SensorState) -> SensorState:
    """Bias the sensor: from the next sample on it reads zero for the current load.

    The offset is the current filtered value (before tare, so re-taring works on the
    un-tared signal); before any sample the tare is applied at the first one.
    """
    if state.filtered is None:
        return SensorState(None, state.tare_offset, state.tared, tare_pending=True)
    return SensorState(state.filtered, state.filtered, tared=True)


def clear_tare(state: SensorState) -> SensorState:
    """Remove the tare offset: readings are the filtered raw values again."""
    return SensorState(state.filtered, np.zeros(6), tared=False)


def measure(
    state: SensorState,
    wrench_true_S: Sequence[float] | np.ndarray,
    noise: Sequence[float] | np.ndarray | None,
    params: SensorParams,
    dt: float | None = None,
) -> tuple[SensorState, np.ndarray, int, np.ndarray]:
    """One sample: -> (new state, counts (6,) int64, status byte, wrench_measured (6,)).

    ``wrench_true_S`` (6,) [N m; N] is the true wrench in the sensor frame; ``noise`` (6,)
    unit-variance draws scaled here by the params' standard deviations (None = none);
    ``dt`` the time since the previous sample, s (None = 1 / rate_hz). ``wrench_measured``
    is counts / counts_per_unit, what a host decodes. A non-finite wrench or noise is a
    sensor fault: zero counts with STATUS_FAULT and the state unchanged (no exception in
    the sample loop). Wrong shapes or a bad dt are programming errors: ConfigError.
    """
    step = params.period_s if dt is None else float(dt)
    if not (math.isfinite(step) and step > 0):
        raise ConfigError(f"must be a finite time > 0 s, got {dt!r}", key="measure.dt")
    true = np.asarray(wrench_true_S, dtype=float)
    if true.shape != (6,):
        raise ConfigError(f"must have shape (6,), got {true.shape}", key="measure.wrench_true_S")
    z = np.zeros(6) if noise is None else np.asarray(noise, dtype=float)
    if z.shape != (6,):
        raise ConfigError(f"must have shape (6,), got {z.shape}", key="measure.noise")
    tl, zl = true.tolist(), z.tolist()
    if not (all(map(math.isfinite, tl)) and all(map(math.isfinite, zl))):
        status = STATUS_FAULT | (STATUS_TARED if state.tared else 0)
        return state, np.zeros(6, dtype=np.int64), status, np.zeros(6)

    # the docstring's list per component, in plain floats: on 6-vectors numpy's call
    # overhead was most of the cost (44 us a sample against ~12). The operations and their
    # order are the vectorised code's, so every value is the same to the bit (IEEE: a
    # float64 array's +, -, * are Python's float's; np.rint and round() both round half
    # to even; tests/test_sensor_model.py holds the two against each other)
    bias, std, cpu, scale, lo, hi = params._floats
    sensed = []
    saturated = False
    for i in range(6):
        r = (tl[i] + bias[i]) + std[i] * zl[i]  # 1. (true + bias) + std * noise
        c = r if r >= lo[i] else lo[i]  # 2. range
        c = c if c <= hi[i] else hi[i]
        saturated = saturated or c != r
        sensed.append(c)
    if state.filtered is None:  # 3. low-pass, starting settled
        filt = sensed
    else:
        g = params.filter_gain(step)
        filt = [p + g * (x - p) for p, x in zip(state.filtered.tolist(), sensed, strict=True)]
    new = _state(np.array(filt), state.tare_offset, state.tared)
    if state.tare_pending:
        new = tare(new)
    counts = []
    for f, off, k in zip(filt, new.tare_offset.tolist(), cpu, strict=True):
        q = round((f - off) * k)  # 4, 5 (ties to even)
        n = INT16_MIN if q < INT16_MIN else INT16_MAX if q > INT16_MAX else q
        saturated = saturated or n != q
        counts.append(n)
    status = (STATUS_SATURATED if saturated else 0) | (STATUS_TARED if new.tared else 0)
    # as the host decodes: counts times scale
    return (new, np.array(counts, dtype=np.int64), status,
            np.array([n * k for n, k in zip(counts, scale, strict=True)]))
