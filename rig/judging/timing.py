"""A realtime run's timing, and the theory replayed at it: the one place that decides
whether a run's verdict measures the law.

A realtime run has the timing it had: each command the plant applied answered one state
and used one F/T sample, each a known number of plant steps old, and the watchdog held
the arm for some steps or for none. :func:`sequence` reads that from the log. The row's
own linearised sampled-data model (:func:`loop_of`: the 1-D force loop of Section V on a
rigid surface, the whole arm in contact on a spring one, the position tracker of Section
III otherwise), split at its links into the plant's step and the controller's answer
(:class:`SplitLoop`), is stepped with exactly that sequence from the run's own initial
error (:func:`replay`). Its growth per sample (the spectral radius, where the timing is
constant) and its class, converged or unstable, are "the theory at this run's timing".

:func:`judge` gives a run's :class:`~forcerig.rig.judging.results.RunTiming`: its timing
quality (overruns, clock slips, the plant's lag, the delay histograms, the watchdog, lost
and reordered messages, the replay) -- reported, never a veto -- and, only where the
replay cannot stand for the run, why (TIMING NOT MET):

(a) the replayed class is not the claim's (:func:`claim_class`): the machine's timing
    changed what the theory predicts, so the claim was not tested here;
(b) the plant fell behind the wall clock by more than :data:`MAX_LAG_SHARE` of the run, or
    more than :data:`MAX_LATE_SHARE` of its steps woke late: it was not a realtime run;
(c) the watchdog held the arm, or no command was applied.

A lockstep run has no wall clock: its timing is met by construction, and its replay (of
the injected delays, jitter included) is the replay's own test oracle.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from forcerig.bus.wire import schema
from forcerig.controller.runner import controller_model
from forcerig.controller.section3 import theory as s3theory
from forcerig.controller.section5 import theory as tf
from forcerig.controller.section5.laws import NORMAL_FORCE_LAWS
from forcerig.rig import scenario as scen_mod
from forcerig.rig.judging.contact_theory import (
    ArmContact,
    force_direction,
    force_loop,
    gains,
    sampled_force_radius,
)
from forcerig.rig.judging.results import Replayed, RunTiming
from forcerig.rig.metrics.logtable import Index, column
from forcerig.rig.scenario import Scenario

if TYPE_CHECKING:
    from forcerig.rig.metrics.analysis import Log

#: The plant's lag behind the wall clock at the end of a run, as a share of the run, past
#: which it was not a realtime run (b). Chosen so that a few clock slips of a few periods
#: (tens of ms in a 3 s run, ~1%) leave a run realtime, whose timing the replay reads; past
#: a tenth the plant ran at under 0.9x the wall clock, and the delays the network gave were
#: those of a slower loop than the row's.
MAX_LAG_SHARE = 0.10
#: The share of the plant's steps that may wake more than a period late (b), for the same
#: reason: a run with more than one step in ten late was not paced at its rate.
MAX_LATE_SHARE = 0.10
#: The first samples of a replay left out of its growth rate (the initial error's transient).
SKIP_SAMPLES = 30

CONVERGED, UNSTABLE = "converged", "unstable"
#: The word every command gives a run the replay cannot stand for, instead of a verdict.
NOT_MET = "TIMING NOT MET"


# -- the loop's timing, from a log ---------------------------------------------------
@dataclass(frozen=True)
class Sequence:
    """The loop's timing over a run: per plant step, and per command.

    Plant step k takes state k to state k + 1 (state k + 1 reports it). Commands are in
    the controller's order (their seq), each answering one state with one F/T sample.
    """

    applied: np.ndarray  # per plant step: the command applied (its place below), -1: none
    held: np.ndarray  # per plant step: the watchdog held the arm (bool)
    cmd_state: np.ndarray  # per command: the state it answered
    cmd_sample: np.ndarray  # per command: the state its F/T sample measured, -1: none
    cmd_law: np.ndarray  # per command: the law answered ('ok'), not its approach or taring

    @property
    def steps(self) -> int:
        """Plant steps in the log."""
        return len(self.applied)

    def ages(self) -> tuple[np.ndarray, np.ndarray]:
        """(state age, F/T age) of each step that applied a command, in plant steps: how
        old the state and the F/T sample behind it were (-1 where it used no sample)."""
        k = np.flatnonzero(self.applied >= 0)
        a = self.applied[k]
        s = self.cmd_sample[a]
        return k - self.cmd_state[a], np.where(s >= 0, k - s, -1)


def constant(steps: int, delay: int, ft_delay: int = 0) -> Sequence:
    """The timing of a loop with one fixed delay: the command answering state k - delay
    applied at step k, its F/T sample ``ft_delay`` states older than its state (the
    fixed-delay theory's timing, against which a replay is checked)."""
    k = np.arange(steps)
    cmd_state = np.arange(steps)
    return Sequence(np.where(k >= delay, k - delay, -1), np.zeros(steps, bool), cmd_state,
                    np.maximum(cmd_state - ft_delay, -1), np.ones(steps, bool))


def sequence(log: Log) -> Sequence:
    """The loop's timing sequence of a log (lost messages are simply absent from it: a
    state lost is one the controller never answered, a command lost one the plant never
    applied, a CAN sample lost one no command used; reordered ones were dropped, and
    their receivers used the newest they had)."""
    i64 = np.int64
    states, cmds, samples = log.get(schema.STATE), log.get(schema.COMMAND), log.get(
        schema.SAMPLE)
    st_step = column(states, "step", i64) if states else np.zeros(0, i64)
    n = int(st_step.max()) if st_step.size else 0
    applied = np.full(n, -1, i64)
    held = np.zeros(n, bool)
    if not cmds or not states:
        return Sequence(applied, held, np.zeros(0, i64), np.zeros(0, i64), np.zeros(0, bool))
    seq = column(cmds, "seq", i64)
    order = np.argsort(seq, kind="stable")
    seq = seq[order]
    cmd_state = column(cmds, "step", i64)[order]
    ft = column(cmds, "ft_sample", i64)[order]
    law = np.asarray(column(cmds, "status", object)[order] == "ok", bool)
    cmd_sample = np.full(len(seq), -1, i64)
    if samples:
        found, at = Index(column(samples, "sample", i64)).find(ft)
        ok = found & (ft >= 0)
        cmd_sample[ok] = column(samples, "step", i64)[at[ok]]
    later = st_step >= 1
    k = st_step[later] - 1
    cseq = column(states, "cmd_seq", i64)[later]
    held[k] = np.asarray(column(states, "mode", object)[later] != "run", bool)
    found, at = Index(seq).find(cseq)
    use = found & (cseq >= 0) & ~held[k]
    applied[k[use]] = at[use]
    return Sequence(applied, held, cmd_state, cmd_sample, law)


def histogram(ages: np.ndarray, cap: int = 12) -> dict[str, int]:
    """Counts of each age (samples), the ages past ``cap`` together as ``"CAP+"``."""
    ages = ages[ages >= 0]
    if not ages.size:
        return {}
    out = {str(i): int(c) for i, c in zip(*np.unique(np.minimum(ages, cap), return_counts=True),
                                          strict=True)}
    if str(cap) in out and int(ages.max()) > cap:
        out[f"{cap}+"] = out.pop(str(cap))
    return out


# -- the row's model, split at its links -----------------------------------------------
@dataclass(frozen=True)
class SplitLoop:
    """A linearised sampled-data loop split at its links (deviations from equilibrium).

    The plant: ``p' = Ap p + Bp u`` over one step under the applied command u. The F/T
    reading a state gives: ``f = Cf p``. The controller's answer to the state p_j with the
    reading f_s: memory ``c' = Ac c + Bcp p_j + Bcf f_s``, then ``u = Dc c' + Dp p_j + Df f_s``.
    ``E`` picks the error whose growth is the class (the force error; the joints' error).
    """

    name: str
    Ap: np.ndarray
    Bp: np.ndarray
    Cf: np.ndarray
    Ac: np.ndarray
    Bcp: np.ndarray
    Bcf: np.ndarray
    Dc: np.ndarray
    Dp: np.ndarray
    Df: np.ndarray
    E: np.ndarray

    @property
    def size(self) -> int:
        """The plant's state size."""
        return len(self.Ap)


def _probe(name: str, m: int, nc: int, nu: int,
           control: Callable[[np.ndarray, float, np.ndarray], tuple[np.ndarray, np.ndarray]],
           plant: Callable[[np.ndarray, np.ndarray], np.ndarray], cf: np.ndarray,
           E: np.ndarray) -> SplitLoop:
    """The matrices of a loop whose two halves are given as linear functions."""
    Ap = np.column_stack([plant(e, np.zeros(nu)) for e in np.eye(m)])
    Bp = np.column_stack([plant(np.zeros(m), e) for e in np.eye(nu)])
    # the controller: its memory's update and the output from the updated memory
    zc, zp = np.zeros(nc), np.zeros(m)
    Ac = np.column_stack([control(zp, 0.0, e)[0] for e in np.eye(nc)])
    Bcp = np.column_stack([control(e, 0.0, zc)[0] for e in np.eye(m)])
    Bcf = control(zp, 1.0, zc)[0]
    out_c = np.column_stack([control(zp, 0.0, e)[1] for e in np.eye(nc)])
    # u = Dc c' + Dp p + Df f, with c' = Ac c + ...: Dc from the memory's own path
    Dc = out_c @ np.linalg.pinv(Ac) if np.any(Ac) else np.zeros((nu, nc))
    Dp = np.column_stack([control(e, 0.0, zc)[1] for e in np.eye(m)]) - Dc @ Bcp
    Df = control(zp, 1.0, zc)[1] - Dc @ Bcf
    return SplitLoop(name, Ap, Bp, cf, Ac, Bcp, Bcf, Dc, Dp, Df, E)


def _force_1d(scen: Scenario) -> SplitLoop:
    """The 1-D force loop of Section V (``controller.section5.theory``): p = [x, v, f], or
    p = [f] on a rigid surface (it does not move)."""
    loop, dt = force_loop(scen), scen.run.dt
    law, g = tf.as_law(gains(scen))
    m = 1 if loop.rigid else 3

    def xv(p: np.ndarray) -> tuple[float, float]:
        return (0.0, 0.0) if loop.rigid else (float(p[0]), float(p[1]))

    def control(p: np.ndarray, f: float, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mem, F = tf.paper_force(law, float(c[0]), f, *xv(p), g, dt)
        return np.array([mem]), np.array([F])

    def plant(p: np.ndarray, u: np.ndarray) -> np.ndarray:
        x, v, f = tf.plant_step(loop, dt, *xv(p), float(u[0]))
        return np.array([f] if loop.rigid else [x, v, f])

    pick = np.eye(m)[-1]
    return _probe(f"1-D force loop {_eq(law)} (Section V)", m, 1, 1, control, plant, pick,
                  pick[None, :])


def _arm(scen: Scenario) -> SplitLoop:
    """The whole arm in contact (``contact_theory.ArmContact``): p = [dq, v, f]."""
    arm = ArmContact(scen)
    nj = arm.nj

    def control(p: np.ndarray, f: float, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mem, tau = arm.control(p[:nj], p[nj:2 * nj], f, float(c[0]))
        return np.array([mem]), tau

    def plant(p: np.ndarray, u: np.ndarray) -> np.ndarray:
        dq, v, f = arm.plant(p[:nj], p[nj:2 * nj], u)
        return np.concatenate([dq, v, [f]])

    pick = np.zeros(2 * nj + 1)
    pick[-1] = 1.0
    return _probe(f"whole arm in contact, {_eq(scen.controller.law)} (Section V)",
                  2 * nj + 1, 1, nj, control, plant, pick, pick[None, :])


def tracker_linearised(scen: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(M, D, K, law) of the position tracker linearised at q_d: the scenario's Section III
    law, or the task PD (3.3b) that the Section IV and V laws ride on."""
    from forcerig.controller.lawbook.paper import build_law

    tracker = scen
    if scen.controller.law not in ("joint_pd", "task_pd", "hybrid"):
        tracker = scen_mod.with_overrides(
            scen, {"controller.law": "task_pd", "disturbance.kind": "none"}, "tracker")
    model = controller_model(tracker)
    law = build_law(tracker, model)
    q_d = np.asarray(tracker.controller.q_d, dtype=float)
    M, D, K = s3theory.linearise(model, law, q_d, np.zeros(3), "tip")
    return M, D, K, tracker.controller.law


def _tracker(scen: Scenario) -> SplitLoop:
    """The position tracker (``controller.section3.theory.sampled_poles``' loop): p = [q, v]."""
    M, D, K, law = tracker_linearised(scen)
    n, dt = len(M), scen.run.dt
    Minv = np.linalg.inv(M)

    def control(p: np.ndarray, f: float, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return c, -K @ p[:n] - D @ p[n:]

    def plant(p: np.ndarray, u: np.ndarray) -> np.ndarray:
        v = p[n:] + dt * Minv @ u
        return np.concatenate([p[:n] + dt * v, v])

    E = np.hstack([np.eye(n), np.zeros((n, n))])
    return _probe(f"position tracker {_eq(law)} (Section III)", 2 * n, 1, n,
                  control, plant, np.zeros(2 * n), E)


def _eq(law: str) -> str:
    """A law of the paper's by its equation number, ``(5.20)``; another by its name."""
    from forcerig.controller.lawbook.find import law_class

    return getattr(law_class(law), "equation", law)


def is_force_run(scen: Scenario) -> bool:
    """A Section V force law pressing a surface: its class is the force loop's."""
    return scen.controller.law in NORMAL_FORCE_LAWS and scen.environment.kind != "free"


def loop_of(scen: Scenario) -> SplitLoop | None:
    """The row's own linearised model, split at its links (None: a law of the user's own,
    which has no theory here): the 1-D force loop on a rigid surface and the whole arm on
    a spring one (as ``contact_theory.force_prediction`` judges each), else the tracker."""
    from forcerig.controller.config import PAPER_LAWS

    if is_force_run(scen):
        return _force_1d(scen) if scen.environment.kind == "wall" else _arm(scen)
    if scen.controller.law not in PAPER_LAWS:
        return None
    return _tracker(scen)


def unimpaired(scen: Scenario, delay: int | None = None) -> Scenario:
    """The scenario at the timing its claim was made for: no link impaired, and the loop's
    delay ``delay`` samples where given (``link.command_delay``; the F/T's own delay 0)."""
    over: dict[str, object] = {f"link.{name}": {} for name in
                               ("state", "truth", "can", "command")}
    if delay is not None:
        over |= {"link.command_delay": delay, "link.ft_delay": 0}
    return scen_mod.with_overrides(scen, over, "timing")


def claim_class(scen: Scenario) -> str:
    """The class the row's claim expects of this run: the sampled-data theory at the
    timing the claim was made for (the scenario's structural delays, its links
    unimpaired). For the demo's laws, the paper's own words: (5.20) converges for
    K_F < 1 and diverges for K_F > 1, (5.22) holds f_des. A position law: converged (its
    tracker is refused before a run unless it is stable there)."""
    if is_force_run(scen):
        return CONVERGED if sampled_force_radius(unimpaired(scen)) < 1.0 else UNSTABLE
    return CONVERGED


def fixed_radius(scen: Scenario, delay: int) -> float:
    """The fixed-delay theory's spectral radius at ``delay`` samples (what a single delay
    says: the run's median, for the table beside the replay)."""
    s = unimpaired(scen, delay)
    if is_force_run(s):
        return sampled_force_radius(s)
    return tracker_radius_at(s, delay)[0]


def tracker_radius_at(scen: Scenario, delay: int) -> tuple[float, str]:
    """(|pole| max, law) of the tracker's sampled loop at q_d, ``delay`` samples late; a
    redundant arm's self-motion, neutral under the task PD, is not counted."""
    M, D, K, law = tracker_linearised(scen)
    poles = s3theory.sampled_poles(M, D, K, scen.run.dt, delay)
    if law == "task_pd":
        poles = s3theory.without_self_motion(poles, len(M) - 6)
    return float(np.max(np.abs(poles))), law


# -- the replay ------------------------------------------------------------------------
def measured_states(scen: Scenario, log: Log, loop: SplitLoop, n: int) -> np.ndarray:
    """The run's own states as the model's deviations, ``n + 1`` of them (state 0 .. n):
    the force error along n (f - f_des, DART's one-step gaps merged), and for the arm and
    the tracker the joints' deviations from q_d and their velocities. Needs the fields
    ``rig.metrics.analysis.ANALYSED`` keeps."""
    from forcerig.rig.metrics.analysis import merge_solver_gaps

    P = np.zeros((n + 1, loop.size))
    states, truths = log.get(schema.STATE), log.get(schema.TRUTH)
    if truths and is_force_run(scen):
        k = column(truths, "step", np.int64)
        f = -column(truths, "f_contact_W", float) @ force_direction(scen)
        f, _, _ = merge_solver_gaps(f, column(truths, "in_contact", bool))
        ok = k <= n
        P[k[ok], loop.size - 1] = f[ok] - scen.controller.f_des
        if scen.environment.kind == "wall":
            return P
    if states:
        k = column(states, "step", np.int64)
        ok = k <= n
        q = column(states, "q", float)[ok]
        nj = q.shape[1]
        P[k[ok], :nj] = q - np.asarray(scen.controller.q_d, dtype=float)
        # DART's semi-implicit Euler: q_k = q_(k-1) + dt v_k, so the velocities are the
        # positions' differences (a log read for its analysis keeps no dq)
        P[k[ok][1:], nj:2 * nj] = np.diff(q, axis=0) / scen.run.dt
    return P


def replay(loop: SplitLoop, seq: Sequence, P: np.ndarray, start: int) -> Replayed:
    """Step ``loop`` with the run's own timing ``seq`` from its own states ``P``.

    The controller answers, in its order, the commands from the first of the law's own
    at or after state ``start`` on, each from the state and the F/T sample it used, its
    memory from the law's own start (0, a deviation of 0 at the switch: the integral of
    (5.22) starts empty, (5.20) has none); the plant applies, each step, the command it
    applied. Until the first of the law's commands is applied the plant's states are the
    run's own (``P``); from then on they are the model's. A step the watchdog held, or one
    on a command that is not the law's (a safe command), applies no deviation. The error
    ``loop.E p`` is renormalised as it grows or dies out (a homogeneous linear loop), and
    its growth rate per sample, from the peaks of its log over windows, is the radius.
    """
    n = seq.steps
    first = np.flatnonzero(seq.cmd_law & (seq.cmd_state >= start))
    if not first.size or n < 2:
        return Replayed(model=loop.name, note="no command of the law to replay")
    i0 = int(first[0])
    P = np.array(P, dtype=float)
    m, nc, ncmd = loop.size, loop.Ac.shape[0], len(seq.cmd_state)
    Ap, Bp, Cf = loop.Ap, loop.Bp, loop.Cf
    # a command, from the memory before it, the state and the reading, in one product:
    # [Bp u; c'] = G [c; p_j; f], with u = Dc c' + Dp p_j + Df f
    Wc, Wp, Wf = loop.Dc @ loop.Ac, loop.Dc @ loop.Bcp + loop.Dp, loop.Dc @ loop.Bcf + loop.Df
    G = np.block([[Bp @ Wc, Bp @ Wp, (Bp @ Wf)[:, None]],
                  [loop.Ac, loop.Bcp, loop.Bcf[:, None]]])
    BU = np.zeros((ncmd, m))  # each command's effect on the plant, Bp u
    buf = np.zeros(nc + m + 1)
    has_f = bool(np.any(Cf))
    big = np.iinfo(np.int64).max
    # the rows a command still to come reads, and the commands a step still to come
    # applies (from each on): what a renormalisation must scale, nothing older
    refs = np.where(seq.cmd_sample >= 0, np.minimum(seq.cmd_state, seq.cmd_sample),
                    seq.cmd_state)
    need_from = [*np.minimum.accumulate(refs[::-1])[::-1].tolist(), big]
    live = np.where(seq.applied >= 0, seq.applied, big)
    apply_from = [*np.minimum.accumulate(live[::-1])[::-1].tolist(), big]
    cmd_state, cmd_sample = seq.cmd_state.tolist(), seq.cmd_sample.tolist()
    cmd_law, applied, held = seq.cmd_law.tolist(), seq.applied.tolist(), seq.held.tolist()
    ready = np.maximum(seq.cmd_state, seq.cmd_sample).tolist()  # the newest state it needed
    # a plant of one state (the 1-D loop on a rigid surface) in Python's floats: ~5x faster
    scalar = m == 1 and nc == 1
    if scalar:
        g = G.tolist()
        a_p, cf = float(Ap[0, 0]), float(Cf[0])
        p1, bu1, mem = P[:, 0].tolist(), [0.0] * ncmd, 0.0
    scale = np.zeros(n + 1)  # ln of what each row of P is to be multiplied by
    ptr, began, scale_log = i0, -1, 0.0
    for k in range(ready[i0], n):
        while ptr < ncmd and ready[ptr] <= k:
            if cmd_law[ptr]:
                s = cmd_sample[ptr]
                if scalar:
                    f = cf * p1[s] if s >= 0 else 0.0
                    pj = p1[cmd_state[ptr]]
                    bu1[ptr] = g[0][0] * mem + g[0][1] * pj + g[0][2] * f
                    mem = g[1][0] * mem + g[1][1] * pj + g[1][2] * f
                else:
                    buf[nc:nc + m] = P[cmd_state[ptr]]
                    buf[-1] = float(Cf @ P[s]) if has_f and s >= 0 else 0.0
                    out = G @ buf
                    BU[ptr] = out[:m]
                    buf[:nc] = out[m:]
            ptr += 1
        a = applied[k]
        if began < 0:
            if a < i0 or held[k]:
                continue  # the run's own state, not yet the law's loop
            began = k
        on = a >= i0 and cmd_law[a] and not held[k]  # else held, or a safe command: none
        if scalar:
            p1[k + 1] = a_p * p1[k] + (bu1[a] if on else 0.0)
        else:
            P[k + 1] = Ap @ P[k] + BU[a] if on else Ap @ P[k]
        scale[k + 1] = scale_log
        if k % 8 == 0:
            size = abs(p1[k + 1]) if scalar else float(np.max(np.abs(P[k + 1])))
            if size > 1e100 or 0.0 < size < 1e-100:  # renormalise: the loop is linear
                lo, first_live = min(need_from[ptr], k + 1), min(apply_from[k + 1], ptr)
                if scalar:
                    p1[lo:k + 2] = [x / size for x in p1[lo:k + 2]]
                    bu1[first_live:ptr] = [x / size for x in bu1[first_live:ptr]]
                    mem /= size
                else:
                    P[lo:k + 2] /= size
                    BU[first_live:ptr] /= size
                    buf[:nc] /= size
                scale_log += math.log(size)
                scale[lo:k + 2] = scale_log
    if scalar:
        P[:, 0] = p1
    if began < 0:
        return Replayed(model=loop.name, note="none of the law's commands was applied")
    with np.errstate(divide="ignore"):
        logerr = np.log(np.max(np.abs(P @ loop.E.T), axis=1)) + scale
    logerr[:began + 1] = np.nan
    rate = _growth(logerr[began + 1:], max(int(np.max(seq.ages()[0], initial=1)), 1))
    radius = math.exp(rate) if not math.isnan(rate) else math.nan
    return Replayed(
        model=loop.name, start_step=began, steps=n - began,
        radius=radius, cls=(UNSTABLE if radius >= 1.0 else CONVERGED)
        if not math.isnan(radius) else "", error_start=float(math.exp(logerr[began + 1])),
        log_error_end=float(logerr[n]),
        note="" if not math.isnan(radius) else "too short a replay for a growth rate")


def _growth(logerr: np.ndarray, max_age: int) -> float:
    """Growth per sample (log) of an error from the peaks of its log over windows a few
    of the loop's delays long, over the replay's second half (its slowest mode then
    dominates: the asymptotic rate, which for a constant delay is ln of the spectral
    radius), or all but its first :data:`SKIP_SAMPLES` when it is short."""
    x = logerr[logerr.size // 2:] if logerr.size > 400 else (
        logerr[SKIP_SAMPLES:] if logerr.size > 3 * SKIP_SAMPLES else logerr)
    x = x[np.isfinite(x) | (x == -np.inf)]
    if x.size and np.all(x == -np.inf):
        return -math.inf  # it died out exactly
    w = max(8, 2 * (min(max_age, 50) + 1))
    peaks = np.asarray([x[i:i + w].max() for i in range(0, x.size - w + 1, w)])
    if peaks.size >= 3:
        return float(np.polyfit(np.arange(peaks.size) * w, peaks, 1)[0])
    if x.size >= 2:
        return float((x[-1] - x[0]) / (x.size - 1))
    return math.nan


# -- the verdict ------------------------------------------------------------------------
def law_start(scen: Scenario, log: Log) -> int:
    """The state the replay starts from: a force law's first contact (the force loop
    exists once the tool touches), else the run's first state."""
    if not is_force_run(scen):
        return 0
    truths = log.get(schema.TRUTH)
    contact = column(truths, "in_contact", bool) if truths else np.zeros(0, bool)
    return int(column(truths, "step", np.int64)[int(np.argmax(contact))]) if contact.any() \
        else 0


def judge(log: Log, scen: Scenario | None = None) -> RunTiming:
    """A run's timing, its replay, and whether the replay stands for it (``not_met``).
    ``scen``: the variant the log ran (default: the log's own scenario)."""
    from forcerig.rig.metrics.analysis import links

    scen = scen or log.scenario
    seq = sequence(log)
    plant = log.stats().get("plant")
    counters = plant.counters if plant else {}
    states = log.get(schema.STATE)
    steps = len(states)
    state_age, ft_age = seq.ages()
    lag_ms = 0.0
    if steps > 1:  # how far the last state was sent behind its schedule from the first
        send = column(states, "send_ns", np.int64)
        k = column(states, "step", np.int64)
        lag_ms = max(0.0, float((send[-1] - send[0]) / 1e6 - (k[-1] - k[0]) * scen.run.dt * 1e3))
    loop = loop_of(scen)
    out = RunTiming(
        clock=scen.run.clock, steps=steps, overruns=int(counters.get("overruns", 0)),
        clock_slips=int(counters.get("clock_slips", 0)), lag_ms=lag_ms,
        watchdog_spells=int(counters.get("watchdog_trips", 0)),
        stale_steps=int(counters.get("commands_stale", 0)),
        held_steps=int(np.count_nonzero(seq.held)), applied=int(state_age.size),
        state_age=histogram(state_age), ft_age=histogram(ft_age),
        messages={link: dict(v) for link, v in links(log).links.items()},
        claim=claim_class(scen) if loop is not None else "")
    if state_age.size:
        out.median_delay = max(1, round(float(np.median(state_age))))
    if loop is not None:
        if out.median_delay is not None:
            out.fixed_radius = fixed_radius(scen, out.median_delay)
        P = measured_states(scen, log, loop, seq.steps)
        out.replay = replay(loop, seq, P, law_start(scen, log))
    out.not_met = "; ".join(not_met(out, scen.run.duration))
    return out


def not_met(t: RunTiming, duration_s: float) -> list[str]:
    """Why the replay cannot stand for a realtime run, each reason named (a), (b) or (c);
    none under lockstep, and none for a run the replay stands for."""
    if t.clock != "realtime":
        return []
    why = []
    r = t.replay
    if r is not None and r.cls and t.claim and r.cls != t.claim:
        why.append(f"(a) the theory at this run's timing says {r.cls} (|z| {r.radius:.3f}, "
                   f"{r.model}), the claim {t.claim}: this machine's timing changed what the "
                   "theory predicts, so the claim was not tested")
    late_share = t.overruns / t.steps if t.steps else 0.0
    if t.steps and (t.lag_ms > MAX_LAG_SHARE * duration_s * 1e3 or late_share > MAX_LATE_SHARE):
        why.append(f"(b) not a realtime run: the plant ended {t.lag_ms:.0f} ms behind the wall "
                   f"clock and {t.overruns} of {t.steps} steps woke late (bounds: "
                   f"{MAX_LAG_SHARE:.0%} of the run, {MAX_LATE_SHARE:.0%} of its steps)")
    if t.watchdog_spells or t.stale_steps:
        why.append(f"(c) the watchdog held the arm {max(t.watchdog_spells, 1)} time(s)"
                   + (f", {t.stale_steps} step(s) of them on stale commands"
                      if t.stale_steps else ""))
    elif not t.applied:
        why.append("(c) no command was applied")
    return why


def summary(t: RunTiming) -> str:
    """One line of a run's timing quality: overruns, slips, lag, delays, the replay."""
    if t.clock != "realtime":
        parts = ["lockstep"]
    else:
        parts = [f"{t.overruns} overruns, {t.clock_slips} slips in {t.steps} steps, "
                 f"lag {t.lag_ms:.0f} ms"]
    parts.append(f"state age {t.state_age}")
    if t.ft_age:
        parts.append(f"F/T age {t.ft_age}")
    if t.messages:
        parts.append(f"links {t.messages}")
    r = t.replay
    if r is not None and r.cls:
        parts.append(f"replayed {r.cls} |z| {r.radius:.3f}"
                     + (f" (fixed delay {t.median_delay}: |z| {t.fixed_radius:.3f})"
                        if t.fixed_radius is not None else ""))
    elif r is not None:
        parts.append(f"no replay: {r.note}")
    return "; ".join(parts)


def verdict_line(t: RunTiming) -> str:
    """What a realtime run's timing means for its verdict, in one line."""
    if t.not_met:
        return f"{NOT_MET}: {t.not_met}"
    r = t.replay
    if r is not None and r.cls:
        return (f"the theory at this run's timing ({r.model}) says {r.cls}, |z| "
                f"{r.radius:.3f}: the run is judged against it")
    return "no theory to replay (a law of the user's own): judged by its own checks"


def not_met_verdict(names: list[str], what: str = "the claim was") -> str:
    """The closing verdict of a command some of whose runs (``names``) the replay cannot
    stand for: run, demo and paper say it in these words."""
    return (f"{NOT_MET} in {', '.join(names)}: the theory replayed at those runs' own "
            f"timing cannot stand for them; {what} neither reproduced nor refuted")
