"""What judging a log gives, as types: a check, a run's comparison with the theory, and
the whole analysis of a log (``forcerig analyse``), each a msgspec Struct.

At the bottom of ``rig.judging``, so that every layer above reads them by name: the rows'
claims across variants (``section3``, ``claims``), the verdicts (``verdict``), the
experiments and the terminal's summary. ``msgspec.to_builtins`` of each is its JSON.
"""

from __future__ import annotations

import math
from typing import Any

import msgspec
import numpy as np

from forcerig.bus.wire import schema
from forcerig.rig.metrics.figures import (
    CanCheck,
    ForceMetrics,
    HopLatency,
    LinkReport,
    LoopDelay,
    Losses,
    SteadyState,
)


def _numpy_as_python(obj: Any) -> Any:
    """A numpy scalar or array as Python's own (msgspec encodes neither, not even the
    float64 that is a subclass of float): what a prediction computed with numpy holds."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def to_builtins(obj: Any) -> Any:
    """``obj`` (a result, a list or dict of them) as JSON-able builtins."""
    return msgspec.to_builtins(obj, enc_hook=_numpy_as_python)


class Check(msgspec.Struct, kw_only=True):
    """One verdict: a quantity the theory predicted, what the run measured, and whether
    they agree (``error <= tol``). It encodes to the JSON of a report under these names."""

    quantity: str
    predicted: Any
    measured: Any
    error: float
    tol: float
    unit: str = ""
    verdict: str  # agrees | DISAGREES

    @property
    def agrees(self) -> bool:
        """Whether the measurement agrees with the prediction."""
        return self.verdict == "agrees"


class Comparison(msgspec.Struct, kw_only=True):
    """One run's steady state held against the theory: the prediction and its checks."""

    checks: list[Check] = msgspec.field(default_factory=list)
    prediction: dict[str, Any] | None = None  # the row's predicted quantities, by name
    note: str = ""  # why nothing was compared ("" when it was)


class Replayed(msgspec.Struct, kw_only=True):
    """The row's linearised sampled-data model stepped with a run's own timing
    (``rig.judging.timing.replay``): the theory at this run's timing."""

    model: str  # which model: the 1-D force loop, the whole arm, the position tracker
    start_step: int = -1  # the plant step its loop began at (the law's first command applied)
    steps: int = 0  # plant steps replayed
    radius: float = math.nan  # growth of its error per sample (|z|; < 1: it dies out)
    cls: str = ""  # converged | unstable ("" = no replay: see note)
    error_start: float = 0.0  # the error it began from (N; rad)
    log_error_end: float = math.nan  # ln of the error it ended at
    note: str = ""  # why there is no replay


class RunTiming(msgspec.Struct, kw_only=True):
    """A run's timing as it was, and the theory at it (``rig.judging.timing.judge``): its
    timing quality, reported, and why the replay cannot stand for it (``not_met``)."""

    clock: str
    steps: int  # plant states in the log
    overruns: int = 0  # plant wake-ups more than a period late
    clock_slips: int = 0  # of them, the times the deadlines were given up
    lag_ms: float = 0.0  # how far the plant's last state was behind its schedule, ms
    watchdog_spells: int = 0  # times the arm was held
    stale_steps: int = 0  # steps held on stale commands
    held_steps: int = 0  # steps the plant held the arm
    applied: int = 0  # steps that applied a command
    state_age: dict[str, int] = msgspec.field(default_factory=dict)  # samples: steps
    ft_age: dict[str, int] = msgspec.field(default_factory=dict)  # of the F/T sample used
    messages: dict[str, dict[str, int]] = msgspec.field(default_factory=dict)  # lost, reordered
    median_delay: int | None = None  # the median state age, samples
    fixed_radius: float | None = None  # the fixed-delay theory's |z| at the median
    claim: str = ""  # the class the row's claim expects ("" = no theory: a user's law)
    replay: Replayed | None = None
    not_met: str = ""  # (a), (b), (c): why the replay cannot stand ("" = it stands)


class Analysis(msgspec.Struct, kw_only=True):
    """Everything ``forcerig analyse`` says of one log: what it holds, what the network and
    the CAN bus did, the loop's timing, the steady state and the theory held against it.

    ``msgspec.to_builtins`` of it is the JSON of ``forcerig analyse --json``.
    """

    file: str
    scenario: str  # the row's id (run.id)
    clock: str  # lockstep | realtime
    seed: int
    prefix: str
    can: str  # the CAN bus the run used
    failure: str  # why the run failed ("" = it did not)
    damage: str  # what stopped the reading of a damaged log ("" = none)
    read: int  # messages read
    counts: dict[str, int]  # messages per topic
    lost: dict[str, Losses]  # per sequenced topic
    latency: dict[str, HopLatency]  # per hop of the loop, in flight: sent -> arrived
    loop_delay: LoopDelay
    links: LinkReport
    can_check: CanCheck
    steady_state: SteadyState | None  # None: too short a log
    stats: dict[str, schema.Stats]  # each node's final counters and figures
    timing: str  # why the replay cannot stand for a realtime run ("" = it does, or lockstep)
    warnings: list[str]  # the nodes' warning and error events (the first 50)
    force: ForceMetrics | None = None  # with a contact surface
    # per hop, arrived -> used by the receiver's loop (empty: a log that does not say)
    waiting: dict[str, HopLatency] = msgspec.field(default_factory=dict)
    theory: Comparison = msgspec.field(default_factory=Comparison)
    latency_plot: str = ""  # the latency histogram written beside the log, if any
    run_timing: RunTiming | None = None  # the run's timing quality and its replay

    def to_dict(self) -> dict[str, Any]:
        """The JSON-able form (``forcerig analyse --json``)."""
        return to_builtins(self)
