"""Measure a stability threshold by bisection over real runs (V-2, V-3, V-6).

Each probe is a full run of the rig with one scalar set (lockstep by default; a realtime
probe is judged at its own timing by ``rig.judging.timing``, and one the replay cannot stand
for stops the bisection as TIMING NOT MET); its log is classified by
``rig.analysis.force_metrics``: stable if it converged, or if it still
oscillates but its envelope decays (near the boundary the decay is slow). The bracket shrinks
geometrically (the thresholds span decades), and the measured threshold is the
geometric middle of the last bracket, with the bracket itself as its uncertainty.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from forcerig.rig import scenario as scen_mod
from forcerig.rig.scenario import Scenario

if TYPE_CHECKING:
    from forcerig.rig.launch.setup import Setup
    from forcerig.rig.metrics.figures import ForceMetrics
    from forcerig.rig.recording.recorder import LiveSink

#: keys whose stable side is above the threshold (a minimum stable value)
STABLE_ABOVE = {"controller.d_des_n"}


def stability(fm: ForceMetrics) -> tuple[bool, str]:
    """(stable?, label) of a run from its force metrics.

    Stable if it converged, or if it still oscillates without losing contact while
    its envelope decays (near the boundary the decay is slow); the label says which.
    """
    cls = fm.cls
    stable = cls == "converged" or (cls == "oscillating" and fm.contact_losses == 0
                                    and fm.envelope_rate_per_s is not None
                                    and fm.envelope_rate_per_s < 0)
    label = cls if cls != "oscillating" else "oscillating, " + (
        "decaying" if stable else "persisting")
    return stable, label


@dataclass
class Bisection:
    """The probes of one bisection and what they measured."""

    key: str
    variant: str
    stable_above: bool
    probes: list[tuple[float, str]] = field(default_factory=list)  # (value, class)
    lo: float = math.nan  # bracket: (stable side, unstable side) sorted
    hi: float = math.nan
    failure: str = ""
    timing: str = ""  # a realtime probe the replay at its own timing cannot stand for, and why

    @property
    def threshold(self) -> float:
        """Geometric middle of the final bracket."""
        return math.sqrt(self.lo * self.hi) if self.lo > 0 and self.hi > 0 else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"key": self.key, "variant": self.variant, "threshold": self.threshold,
                "bracket": [self.lo, self.hi], "probes": self.probes, "failure": self.failure,
                "timing": self.timing}


def probe_log(out: Path, variant: str, index: int) -> Path:
    """Where the log of a bisection's probe number ``index`` goes, beside ``out``."""
    return out.with_name(f"{out.stem}.bisect{'.' + variant if variant else ''}"
                         f".{index}{out.suffix}")


def bisect(scen: Scenario, out: Path, variant: str = "", setup: Setup | None = None, *,
           progress: Callable[[str], None] | None = None,
           live: LiveSink | None = None) -> Bisection:
    """Bisect ``scen.bisect.key`` between ``lo`` and ``hi`` with real runs (each set up
    by ``setup``'s probes: by default inproc, ``rig.launch.setup.probe_setup``; their
    records also to ``live``)."""
    from forcerig.rig.judging.timing import judge as judge_timing
    from forcerig.rig.judging.timing import summary as timing_summary
    from forcerig.rig.launch.inproc import launch
    from forcerig.rig.launch.setup import probe_setup
    from forcerig.rig.metrics.analysis import ANALYSED, force_metrics, read_log

    b = scen.bisect
    setup = probe_setup(setup, scen.run.clock)
    base = scen_mod.variant(scen, variant) if variant else scen
    res = Bisection(b.key, variant, b.key in STABLE_ABOVE)
    stable_end, unstable_end = (b.hi, b.lo) if res.stable_above else (b.lo, b.hi)

    def probe(value: float) -> bool | None:
        s = scen_mod.with_overrides(base, {b.key: value}, "bisect")
        path = probe_log(out, variant, len(res.probes))
        r = launch(s, path, setup, progress=False, live=live)
        if not r.ok:
            res.failure = r.failure
            return None
        log = read_log(path, ANALYSED)
        stable, label = stability(force_metrics(log, s))
        if s.run.clock == "realtime":  # judged at its own timing, as every realtime run
            t = judge_timing(log, s)
            label += f"; {timing_summary(t)}"
            if t.not_met:
                res.probes.append((value, label))
                res.timing = f"{b.key} = {value:.4g}: {t.not_met}"
                res.failure = f"timing not met at {res.timing}"
                return None
        res.probes.append((value, label))
        if progress:
            progress(f"{b.key} = {value:.4g}: {label}")
        return stable

    ends = (probe(stable_end), probe(unstable_end))
    if None in ends:
        return res
    if not ends[0] or ends[1]:
        res.failure = (f"the bracket [{b.lo:g}, {b.hi:g}] does not hold the threshold: "
                       f"{stable_end:g} is {'stable' if ends[0] else 'unstable'}, "
                       f"{unstable_end:g} is {'stable' if ends[1] else 'unstable'}")
        return res
    s_val, u_val = stable_end, unstable_end
    for _ in range(max(0, b.runs - 2)):
        mid = math.sqrt(s_val * u_val)
        ok = probe(mid)
        if ok is None:
            return res
        if ok:
            s_val = mid
        else:
            u_val = mid
    res.lo, res.hi = sorted((s_val, u_val))
    return res
