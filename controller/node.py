"""The controller process: joint state and F/T wrench in, the law's torque command out.

It reads the joint state over Zenoh and the wrench from CAN, runs the scenario's law
and publishes torque commands.

The arm model it uses (``controller.arm_model``) is its own, computed from the
published parameter set, not DART's: a controller on real hardware has a model too.
lockstep: tick k waits for state k (and the F/T frames of the sample due at k) from the
transport, then uses the newest state and F/T reading the (possibly impaired) links
have delivered by step k -- an older state again when the state link delays or loses
it (counted ``state_reused``); realtime: every state the network delivers is answered
with the newest F/T reading. Either way the F/T reading is flagged stale when it is
older than ``controller.stale_samples`` samples (and then not used by the force laws),
and a state or reading older than one already used is counted and dropped.
"""

from __future__ import annotations

import time

import can
import numpy as np
from numpy.typing import NDArray

from forcerig.bus.can.canbus import CanInput, Frame, deepen_receive_buffer, open_can
from forcerig.bus.links.linkrx import (
    DueLine,
    Freshness,
    ReceivingEnd,
    StepLink,
    make_impairer,
    receiving_end,
    stamps_arrivals,
)
from forcerig.bus.runtime.mailbox import ByStep
from forcerig.bus.runtime.node import NodeRuntime, Runtime, loop_scheduling, run_node
from forcerig.bus.timing.clock import steps_per
from forcerig.bus.wire.schema import COMMAND, PREFIX, STATE, Command, JointState
from forcerig.controller.config import PAPER_LAWS, ControllerSetup
from forcerig.controller.runner import LawRunner
from forcerig.errors import LAW_EXIT, LawError
from forcerig.sensor import protocol
from forcerig.sensor.protocol import FT_DATA_A_ID, FT_DATA_B_ID, FrameAssembler, FTReading

Vec = NDArray[np.float64]


BAD_TRAFFIC_EVERY = 100  # steps between checks of the CAN error counters
GOOD_COUNTERS = ("frames", "samples", "commands_seen")
WARM_STEPS = 3  # answers a realtime controller computes on a spare before the run


def _report_bad_traffic(
    rt: NodeRuntime, counters: dict[str, int], reported: dict[str, int]
) -> dict[str, int]:
    """Publish a warning event when a CAN error counter grew since the last report."""
    grown = {name: v - reported.get(name, 0) for name, v in counters.items()
             if name not in GOOD_COUNTERS and v > reported.get(name, 0)}
    if grown:
        rt.event("can_bad_traffic", ", ".join(f"{n} +{v}" for n, v in grown.items()), "warn")
    return dict(counters)


class ControllerNode:
    """The controller process's loop over a runtime: :meth:`answer` is one state answered.

    :meth:`run` takes the states as the clock gives them (lockstep: state k for tick k,
    with the F/T frames due by then; realtime: the newest state the network delivered,
    with the frames that arrived meanwhile) and answers each with :meth:`answer`;
    ``bench/steps.py`` times :meth:`take_can` and :meth:`answer` alone, on a fake runtime.
    """

    def __init__(self, rt: NodeRuntime, scen: ControllerSetup, can_spec: str) -> None:
        self.rt = rt
        self.scen = scen
        self.runner = LawRunner(scen)
        self.last_ft_sample = -1
        self.lockstep = lockstep = scen.run.clock == "lockstep"
        dt = scen.run.dt
        self.decim = steps_per(scen.sensor.rate_hz, dt)
        self.ft_offset = scen.link.ft_delay * self.decim  # lockstep: steps, sample to use
        imps = scen.link.impairments
        can_imp = make_impairer(imps["can"], scen.run.seed, "can")
        self.ft_fresh = Freshness("ft", rt.counters)
        # the state link is impaired at the plant's egress in realtime: no stamp needed here
        self.state_in = rt.inbox(STATE, stamped=stamps_arrivals("state", imps["state"],
                                                                 lockstep))
        self.states: ByStep[JointState] = ByStep()  # lockstep: every state, as it came
        self.state_end: ReceivingEnd[JointState] = receiving_end(
            "state", imps["state"], scen.run.seed, dt, lockstep, self.state_in, rt.counters,
            rt.stop, reused="state_reused")
        rt.on_close(self.state_end.close)
        self.latest_ft: FTReading | None = None  # the newest fresh F/T reading
        self.can_link: StepLink[tuple[can.Message | Frame, int]] = StepLink(
            "can", can_imp, dt, rt.counters)
        self.assembler = FrameAssembler()
        self.data_frames = 0
        # realtime with an impaired CAN link: each frame due at its arrival + its delay,
        # taken with the frames that arrive (take_can), on the loop's thread
        self.can_wall: DueLine[tuple[can.Message | Frame, int]] | None = (
            None if lockstep or can_imp is None else DueLine("can", can_imp, rt.counters))
        if self.can_wall is not None:
            rt.on_close(self.can_wall.close)
        self.bus = open_can(can_spec)
        rt.on_close(self.bus.shutdown)
        # realtime: the frames are taken on the loop's own thread, all at once each time a
        # state arrives (the F/T sample a state is answered with was sent about a step
        # earlier, so it is in the socket by then). A reader thread of its own cost a
        # wake-up and a GIL hand-over per sample (0.095 core at 1 kHz, measured); the
        # socket's buffer is made deep enough for a loop that stalls for a while
        deepen_receive_buffer(self.bus)
        self.can_in = CanInput(self.bus)
        self.reported = dict(self.assembler.counters)
        self.report_block = 0
        self.n = scen.n_steps
        rt.on_close(self._close_can)
        rt.on_close(lambda: _report_bad_traffic(rt, self.assembler.counters, self.reported))

    # -- CAN ---------------------------------------------------------------------------
    def _feed(self, frame: tuple[can.Message | Frame, int]) -> None:
        msg, recv_ns = frame
        r = self.assembler.feed(msg, recv_ns)  # type: ignore[arg-type]
        if r is not None and self.ft_fresh.accept(r.sample):  # a reordered one is not fresh
            self.latest_ft = r

    def on_frame(self, msg: can.Message | Frame, recv_ns: int) -> None:
        """One frame from the bus, through the CAN link's impairment (if any)."""
        if msg.arbitration_id not in (FT_DATA_A_ID, FT_DATA_B_ID):
            self._feed((msg, recv_ns))  # commands and strangers: not the sensor's link
            return
        i = self.data_frames
        self.data_frames += 1
        if self.lockstep:
            self.can_link.offer(i, (i // 2) * self.decim + self.ft_offset, (msg, recv_ns))
        elif self.can_wall is None:
            self._feed((msg, recv_ns))
        else:
            self.can_wall.offer(i, msg, recv_ns)

    def take_can(self) -> None:
        """Every frame that has arrived (realtime, on the loop's thread), and on an impaired
        CAN link every one that is due (stamped with its due time)."""
        for got in self.can_in.drain_frames():
            self.on_frame(*got)
        if self.can_wall is not None:
            for frame in self.can_wall.due(time.monotonic_ns()):
                self._feed(frame)

    def _frames_until(self, count: int, until: float) -> bool:
        """Read the bus until ``count`` F/T data frames have arrived; False on timeout."""
        while self.data_frames < count and not self.rt.stop.is_set():
            left = until - time.monotonic()
            if left <= 0:
                return False
            got = self.can_in.recv(min(left, 0.05))
            if got is not None:
                self.on_frame(*got)
        return self.data_frames >= count

    def _close_can(self) -> None:
        self.rt.counters["can_errors"] = self.can_in.errors
        for name, value in self.assembler.counters.items():
            self.rt.counters[f"can_{name}"] = value

    # -- the law -----------------------------------------------------------------------
    def answer(self, state: JointState, recv_ns: int, tick: int) -> bool:
        """The command for ``state`` (tick ``tick``), published; False once it was the
        run's last."""
        used_ns = time.monotonic_ns()
        rt, scen, runner = self.rt, self.scen, self.runner
        ft = self.latest_ft
        rt.step = state.step
        decim = self.decim
        stale = ft is None or ft.sample * decim < (
            state.step - (scen.controller.stale_samples + scen.link.ft_delay) * decim)
        if stale:
            rt.counters["ft_stale"] += 1
        q = np.asarray(state.q, dtype=float)
        q.setflags(write=False)  # the model's one pass per step knows it by its object
        dq = np.asarray(state.dq, dtype=float)
        if ft is not None and ft.sample != self.last_ft_sample and not stale:
            runner.update_ft(q, np.asarray(ft.wrench_S, dtype=float))
            self.last_ft_sample = ft.sample
        out = runner.step(q, dq, state.step)  # a LawError (say, a NaN torque) ends the run
        tau, err, status = out.tau, out.err, out.status
        rt.publish(COMMAND, Command(
            step=state.step, seq=rt.next_seq(COMMAND), send_ns=time.monotonic_ns(),
            tau=tau.tolist(), state_seq=state.seq, state_recv_ns=recv_ns,
            ft_sample=-1 if ft is None else ft.sample, ft_recv_ns=0 if ft is None else ft.recv_ns,
            ft_stale=bool(stale), err=err.tolist(), status=status, tick=tick,
            state_used_ns=used_ns))
        if tick // BAD_TRAFFIC_EVERY != self.report_block:  # realtime may skip the exact step
            self.report_block = tick // BAD_TRAFFIC_EVERY
            self.reported = _report_bad_traffic(rt, self.assembler.counters, self.reported)
        return tick < self.n

    def _fetch_state(self, until: float) -> bool:
        got = self.state_in.wait(until - time.monotonic())
        if got is not None:
            self.states.put(got[0].step, *got)
        return got is not None

    def warm(self) -> None:
        """Run an answer's code before the run, on a law runner and a frame assembler of
        their own (the run's are not touched; the arm model, a function of q alone, is
        shared): a process's first calls cost what no later one does, and at the run's
        start every node makes them at once (see ``PlantNode.warm``). A law of the
        scenario's own package is not built twice (its constructor is its own business):
        the model and the F/T path are warmed for it, not its step."""
        scen = self.scen
        q = np.asarray(scen.controller.q_d, dtype=float)
        q.setflags(write=False)
        dq = np.zeros(len(q))
        assembler = FrameAssembler()
        for counter in range(2):
            for frame in protocol.encode_sample([0] * 6, 0, counter):
                assembler.feed(frame, 0)
        if scen.controller.law not in PAPER_LAWS:
            self.runner.model.update(q)
            return
        spare = LawRunner(scen, self.runner.model)
        try:
            for step in range(WARM_STEPS):
                spare.update_ft(q, np.zeros(6))
                spare.step(q, dq, step)
        except LawError:
            pass  # at a made-up state: the run's own steps say what the law does with theirs

    def lockstep_input(self, k: int, timeout: float) -> tuple[JointState, int] | None:
        """Tick ``k``'s inputs under lockstep: state ``k`` from the transport (waited for up
        to ``timeout`` s) and the state the state link has delivered by then, with the F/T
        frames of the sample due at tick ``k`` and what the CAN link has delivered; the
        state to answer and its arrival, None when state ``k`` did not come."""
        rt, end = self.rt, self.state_end
        got = self.states.wait_for(k, self._fetch_state, time.monotonic() + timeout)
        if got is None:
            if not rt.stop.is_set():
                rt.event("timeout", f"no state {k} within {timeout:g} s", "warn")
            return None
        end.offer(got, got[0].step)
        end.hold(k)
        assert end.held is not None  # message 0 is never impaired
        # the F/T frames of the sample due at tick k (ft_delay samples older), then
        # whatever the CAN link has delivered by now
        ft_step = k - self.ft_offset
        if ft_step >= 0:
            s_need = ft_step // self.decim
            if not self._frames_until(2 * s_need + 2, time.monotonic() + timeout) \
                    and not rt.stop.is_set():
                rt.counters["ft_missing"] += 1
            for fr in self.can_link.due(k):
                self._feed(fr)
        return end.held

    def run(self) -> int:
        """Say ready, wait for the start, answer states until the run ends; the exit code."""
        rt, scen = self.rt, self.scen
        if not self.lockstep:
            self.warm()
        rt.ready(publishes=(COMMAND,))
        if not rt.wait_start():
            return 0
        timeout = scen.plant.lockstep_timeout
        end = self.state_end
        k = 0
        while not rt.stop.is_set():
            tick = k
            if self.lockstep:
                held = self.lockstep_input(k, timeout)
                if held is None:
                    continue
                state, recv_ns = held
            else:
                assert end.wall is not None
                fresh = end.wall.next()
                if not fresh:
                    continue
                rt.counters["states_skipped"] += len(fresh) - 1  # answer the newest only
                self.take_can()
                state, recv_ns = fresh[-1]
                tick = state.step
            if not self.answer(state, recv_ns, tick):
                break
            k = tick + 1
        return 0


def _body(rt: NodeRuntime, scen: ControllerSetup, can_spec: str) -> int:
    """The node's run; a law that fails its contract stops it with :data:`LAW_EXIT`, and
    says why in an error event (``law_error``) the orchestrator reports."""
    try:
        return ControllerNode(rt, scen, can_spec).run()
    except LawError as exc:
        return law_failed(rt, exc)


def law_failed(rt: Runtime, exc: LawError) -> int:
    """The law failed its contract: said on the output and in a ``law_error`` event (the
    orchestrator reports it); the node's exit code, :data:`LAW_EXIT`."""
    rt.say(f"[controller] {exc}")
    rt.event("law_error", exc.detail, "error")
    return LAW_EXIT


def main(scen: ControllerSetup, connect: str, can_spec: str, prefix: str = PREFIX) -> int:
    """Run the controller process (its keys under ``prefix``); returns its exit code."""
    prio = loop_scheduling(scen.run, 5)
    return run_node("controller", connect, lambda rt: _body(rt, scen, can_spec), prio, prefix)
