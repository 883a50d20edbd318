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

import threading
import time

import can
import numpy as np
from numpy.typing import NDArray

from forcerig.bus.canbus import CanInput, Frame, deepen_receive_buffer, open_can
from forcerig.bus.linkrx import (
    Freshness,
    ReceivingEnd,
    StepLink,
    WallLink,
    make_impairer,
    receiving_end,
)
from forcerig.bus.mailbox import ByStep
from forcerig.bus.node import NodeRuntime, node_priority, run_node
from forcerig.bus.schema import PREFIX, Command, JointState
from forcerig.controller.config import ControllerSetup
from forcerig.controller.runner import LawRunner
from forcerig.sensor.protocol import FT_DATA_A_ID, FT_DATA_B_ID, FrameAssembler, FTReading

Vec = NDArray[np.float64]


BAD_TRAFFIC_EVERY = 100  # steps between checks of the CAN error counters
GOOD_COUNTERS = ("frames", "samples", "commands_seen")


def _report_bad_traffic(
    rt: NodeRuntime, counters: dict[str, int], reported: dict[str, int]
) -> dict[str, int]:
    """Publish a warning event when a CAN error counter grew since the last report."""
    grown = {name: v - reported.get(name, 0) for name, v in counters.items()
             if name not in GOOD_COUNTERS and v > reported.get(name, 0)}
    if grown:
        rt.event("can_bad_traffic", ", ".join(f"{n} +{v}" for n, v in grown.items()), "warn")
    return dict(counters)


def _loop(rt: NodeRuntime, scen: ControllerSetup, can_spec: str) -> int:
    runner = LawRunner(scen)
    model = runner.model
    last_ft_sample = -1
    lockstep = scen.run.clock == "lockstep"
    dt = scen.run.dt
    decim = round(1.0 / (scen.sensor.rate_hz * dt))
    ft_offset = scen.link.ft_delay * decim  # lockstep: steps from a sample to its use
    imps = scen.link.impairments()
    can_imp = make_impairer(imps["can"], scen.run.seed, "can")
    ft_fresh = Freshness("ft", rt.counters)
    state_in = rt.inbox("plant/state", JointState)
    states: ByStep[JointState] = ByStep()  # lockstep: every state, as the transport gave it
    state_end: ReceivingEnd[JointState] = receiving_end(
        "state", imps["state"], scen.run.seed, dt, lockstep, state_in, rt.counters, rt.stop)
    state_fresh, state_link, state_wall = state_end.fresh, state_end.steps, state_end.wall
    rt.on_close(state_end.close)
    latest_ft: list[FTReading] = []  # the newest fresh F/T reading, once there is one
    can_link: StepLink[tuple[can.Message, int]] = StepLink("can", can_imp, dt, rt.counters)
    assembler = FrameAssembler()
    asm_lock = threading.Lock()  # realtime with an impaired CAN link: the delay line feeds too
    data_frames = 0

    def feed(frame: tuple[can.Message, int], _recv_ns: int = 0) -> None:
        msg, recv_ns = frame
        with asm_lock:
            r = assembler.feed(msg, recv_ns)
        if r is not None and ft_fresh.accept(r.sample):  # a reordered sample is not fresh
            latest_ft[:] = [r]

    can_wall: WallLink[tuple[can.Message, int]] = WallLink(
        "can", None if lockstep else can_imp, feed, rt.counters)
    rt.on_close(can_wall.close)

    def on_frame(msg: can.Message | Frame, recv_ns: int) -> None:
        nonlocal data_frames
        if msg.arbitration_id not in (FT_DATA_A_ID, FT_DATA_B_ID):
            feed((msg, recv_ns))  # commands and strangers: not the sensor's link
            return
        i = data_frames
        data_frames += 1
        if lockstep:
            can_link.offer(i, (i // 2) * decim + ft_offset, (msg, recv_ns))
        else:
            can_wall.offer(i, (msg, recv_ns), recv_ns)

    bus = open_can(can_spec)
    rt.on_close(bus.shutdown)
    deepen_receive_buffer(bus)
    can_in = CanInput(bus)
    # realtime: the frames are taken on the loop's own thread, all at once each time a
    # state arrives (the F/T sample a state is answered with was sent about a step
    # earlier, so it is in the socket by then). A reader thread of its own cost a wake-up
    # and a GIL hand-over per sample (0.095 core at 1 kHz, measured); the socket's buffer
    # is made deep enough (deepen_receive_buffer) for a loop that stalls for a while

    def take_can() -> None:
        for got in can_in.drain_frames():
            on_frame(*got)

    def close_can() -> None:
        rt.counters["can_errors"] = can_in.errors
        for name, value in assembler.counters.items():
            rt.counters[f"can_{name}"] = value

    rt.on_close(close_can)
    rt.on_close(lambda: _report_bad_traffic(rt, assembler.counters, reported))
    rt.ready()
    if not rt.wait_start():
        return 0
    n = scen.n_steps
    timeout = scen.plant.lockstep_timeout
    k = 0
    reported = dict(assembler.counters)
    report_block = 0
    current: tuple[JointState, int] | None = None  # the newest state delivered

    def fetch_state(until: float) -> bool:
        got = state_in.wait(until - time.monotonic())
        if got is not None:
            states.put(got[0].step, *got)
        return got is not None

    def frames_until(count: int, until: float) -> bool:
        """Read the bus until ``count`` F/T data frames have arrived; False on timeout."""
        while data_frames < count and not rt.stop.is_set():
            left = until - time.monotonic()
            if left <= 0:
                return False
            got = can_in.recv(min(left, 0.05))
            if got is not None:
                on_frame(*got)
        return data_frames >= count

    while not rt.stop.is_set():
        tick = k
        if lockstep:
            got = states.wait_for(k, fetch_state, time.monotonic() + timeout)
            if got is None:
                if not rt.stop.is_set():
                    rt.event("timeout", f"no state {k} within {timeout:g} s", "warn")
                continue
            state_link.offer(got[0].seq, got[0].step, got)
            fresh_state = False
            for m in state_link.due(k):
                if state_fresh.accept(m[0].seq):
                    current, fresh_state = m, True
            if not fresh_state:
                rt.counters["state_reused"] += 1  # no new state this tick: the last one again
            assert current is not None  # message 0 is never impaired
            state, recv_ns = current
            # the F/T frames of the sample due at tick k (ft_delay samples older), then
            # whatever the CAN link has delivered by now
            ft_step = k - ft_offset
            if ft_step >= 0:
                s_need = ft_step // decim
                if not frames_until(2 * s_need + 2, time.monotonic() + timeout) \
                        and not rt.stop.is_set():
                    rt.counters["ft_missing"] += 1
                for fr in can_link.due(k):
                    feed(fr)
        else:
            assert state_wall is not None
            fresh = state_wall.next()
            if not fresh:
                continue
            rt.counters["states_skipped"] += len(fresh) - 1  # answer the newest only
            take_can()
            current = fresh[-1]
            state, recv_ns = current
            tick = state.step
        ft = latest_ft[0] if latest_ft else None
        rt.step = state.step
        stale = ft is None or ft.sample * decim < (
            state.step - (scen.controller.stale_samples + scen.link.ft_delay) * decim)
        if stale:
            rt.counters["ft_stale"] += 1
        q = np.asarray(state.q, dtype=float)
        dq = np.asarray(state.dq, dtype=float)
        if ft is not None and ft.sample != last_ft_sample and not stale:
            runner.update_ft(q, np.asarray(ft.wrench_S, dtype=float))
            last_ft_sample = ft.sample
        out = runner.step(q, dq)
        tau, err, status = out.tau, out.err, out.status
        if not np.all(np.isfinite(tau)):
            tau, status = model.gravity(q), "fallback: law gave a non-finite torque"
            rt.counters["law_fallbacks"] += 1
        rt.publish("controller/command", Command(
            step=state.step, seq=rt.next_seq("controller/command"), send_ns=time.monotonic_ns(),
            tau=tau.tolist(), state_seq=state.seq, state_recv_ns=recv_ns,
            ft_sample=-1 if ft is None else ft.sample, ft_recv_ns=0 if ft is None else ft.recv_ns,
            ft_stale=bool(stale), err=err.tolist(), status=status, tick=tick))
        if tick // BAD_TRAFFIC_EVERY != report_block:  # realtime may skip the exact step
            report_block = tick // BAD_TRAFFIC_EVERY
            reported = _report_bad_traffic(rt, assembler.counters, reported)
        if tick >= n:
            break
        k = tick + 1
    return 0


def main(scen: ControllerSetup, connect: str, can_spec: str, prefix: str = PREFIX) -> int:
    """Run the controller process (its keys under ``prefix``); returns its exit code."""
    prio = node_priority(scen.run.clock, scen.run.rt_priority, 5)
    return run_node("controller", connect, lambda rt: _loop(rt, scen, can_spec), prio,
                    prefix)
