"""What a log's analysis measures, as types: one msgspec Struct per figure of ``analyse``.

Each is built in one place (``rig/metrics/analysis.py``) and read by name wherever it is
used: the terminal's summary, the paper's checks, a sweep's table, a bisection's verdict.
They encode to the JSON ``forcerig analyse --json`` prints (``msgspec.to_builtins``),
under the same keys as their fields (``ForceMetrics.cls`` as ``class``).
"""

from __future__ import annotations

from typing import Any

import msgspec


class Figures(msgspec.Struct, kw_only=True):
    """Base of the figures: keyword-built structs that encode to plain JSON."""


class HopLatency(Figures, omit_defaults=True):
    """Latency of one hop of the loop, us (no quantile when no message crossed it)."""

    n: int  # messages that crossed the hop
    p50_us: float | None = None
    p99_us: float | None = None
    max_us: float | None = None


class Losses(Figures):
    """Messages of one topic: received, lost, duplicated, and what the sender says it sent."""

    received: int
    lost: int
    duplicates: int
    sent: int | None  # the sender's own count (its final Stats); None if it said none


class LoopDelay(Figures):
    """How many steps old the state was that each applied command answered."""

    n: int = 0  # steps that applied a command
    nominal: int | None = None  # the loop's designed delay, steps; older is late
    histogram: dict[str, int] = msgspec.field(default_factory=dict)  # steps: count (<= 8)
    late: int = 0
    late_fraction: float = 0.0
    max: int = 0


class LinkReport(Figures):
    """What the network did to each link and how the receivers coped (their counters)."""

    impairments: dict[str, dict[str, Any]] = msgspec.field(default_factory=dict)  # changed fields
    links: dict[str, dict[str, int]] = msgspec.field(default_factory=dict)  # link: counter: n
    receivers: dict[str, dict[str, int]] = msgspec.field(default_factory=dict)  # node: reuse: n
    seed: int | None = None  # the impairments' seed (None: the log does not say)


class BusLoad(Figures):
    """The share of the CAN bus's time the recorded frames took (an estimate, see bus_load)."""

    bitrate: float
    span_s: float  # the bus time the frames span
    time_base: str  # sample_rate | send_ns | recv_ns: where span_s came from
    frames_per_s: float
    load_min: float  # no bit stuffing
    load_max: float  # worst-case bit stuffing


class CanCheck(Figures):
    """The recorded CAN frames decoded with the DBC, held against the sensor's own log."""

    frames: int = 0
    topic: str = ""
    sensor_frames_sent: int | None = None  # the sensor's count (None: it said none)
    sensor_frames_recorded: int = 0
    missing_from_log: int | None = None
    samples_decoded: int = 0
    decoded_differs_from_sent: int = 0
    decoder: dict[str, int] = msgspec.field(default_factory=dict)  # the assembler's counters
    bus_load: BusLoad | None = None
    measured_minus_true_mean: list[float] | None = None  # decoded - true wrench, per axis
    measured_minus_true_std: list[float] | None = None


class SteadyState(Figures):
    """Means and spreads over the settle window (the run's last ``run.settle``)."""

    window_s: list[float]  # [start, end] of the window, simulated s
    q: list[float]  # joint angles, rad
    q_spread: float  # largest peak-to-peak of a joint, rad
    tip: list[float]  # tool tip, world, m
    tip_spread: float  # largest distance of the tip from its mean, m
    p_dist: list[float]  # the disturbance point, world, m
    p_dist_bound: float  # its largest distance from its mean, m (the bound (3.11) measured)


class ForceMetrics(Figures):
    """Contact-force figures of a run: its class, the force in the window, the contact."""

    cls: str = msgspec.field(name="class")  # converged|oscillating|bouncing|held|diverging|no data
    f_des: float | None = None  # the force the figures are held against, N
    first_contact_s: float | None = None
    contact_losses: int = 0  # contact broken after the first contact
    contact_losses_window: int = 0  # of them, in the settle window (persistent bouncing)
    solver_gaps_merged: int = 0  # DART's one-step contact gaps merged
    max_force: float | None = None
    mean_force_window: float | None = None  # over the settle window, N
    error_window: float | None = None  # |mean - f_des| over the window, N
    swing_window: float | None = None  # 5-95 percentile range over the window, N
    peak_to_peak_window: float | None = None
    stopped_by_limit: bool = False
    duration_s: float | None = None
    held_window: float | None = None  # share of the window the plant held the arm
    envelope_rate_per_s: float | None = None  # trend of the error's envelope (< 0: dying)
    oscillation_hz: float | None = None  # the swing's main frequency, when it oscillates
    settling_time_s: float | None = None  # last time the error left 5% of f_des
