"""The sensor process: samples the plant's true wrench and puts it on the CAN bus.

For every plant step that falls on a sample (``sensor.rate_hz`` divides the plant rate)
it runs the sensor model (seeded noise, bias, low-pass, tare, quantisation into counts,
saturation bit), encodes the sample into the two DBC frames and sends them. It obeys
FT_CMD frames on the bus (tare, clear tare, reset counter) from the next sample on, and
publishes a ``SensorSample`` per sample so the log has the sensor's timing.

The plant->sensor link may be impaired: under lockstep the sensor still samples at its
own steps but measures the newest truth the link has delivered (an older one again when
the link delays or loses it, counted ``truth_reused``); in realtime it samples the truths
the network delivers. A truth older than one already measured is counted and dropped.
"""

from __future__ import annotations

import time

import can
import numpy as np

from forcerig.bus.canbus import CanInput, open_can
from forcerig.bus.linkrx import ReceivingEnd, receiving_end
from forcerig.bus.node import NodeRuntime, node_priority, run_node
from forcerig.bus.schema import PREFIX, PlantTruth, SensorSample
from forcerig.sensor import protocol
from forcerig.sensor.config import SensorSetup
from forcerig.sensor.model import SensorParams, SensorState, clear_tare, measure, tare

SEED_STREAM = 0x5E  # the sensor's stream of the run's seed


def params_from(scen: SensorSetup) -> SensorParams:
    """The sensor model's parameters from the scenario."""
    s = scen.sensor
    return SensorParams(rate_hz=s.rate_hz, noise_std_force=s.noise_force,
                        noise_std_torque=s.noise_torque, bias=tuple(s.bias),
                        cutoff_hz=s.cutoff_hz or None)


def _loop(rt: NodeRuntime, scen: SensorSetup, can_spec: str) -> int:
    params = params_from(scen)
    decim = round(1.0 / (scen.sensor.rate_hz * scen.run.dt))
    rng = np.random.default_rng([scen.run.seed, SEED_STREAM])
    lockstep = scen.run.clock == "lockstep"
    truths = rt.inbox("plant/truth", PlantTruth)
    end: ReceivingEnd[PlantTruth] = receiving_end(
        "truth", scen.link.impairments()["truth"], scen.run.seed, scen.run.dt, lockstep,
        truths, rt.counters, rt.stop)  # an older truth is never measured
    fresh, step_link, wall = end.fresh, end.steps, end.wall
    rt.on_close(end.close)
    bus = open_can(can_spec)
    rt.on_close(bus.shutdown)
    can_in = CanInput(bus)
    send_many = getattr(bus, "send_many", None)

    def commands() -> list[int]:
        """FT_CMD codes on the bus since the last sample (taken on the loop's thread)."""
        codes = []
        for msg, _ in can_in.drain():
            if msg.arbitration_id != protocol.FT_CMD_ID:
                continue
            code = protocol.decode_command(msg)
            if code is None:
                rt.counters["bad_commands"] += 1
            else:
                codes.append(code)
        return codes

    rt.ready()
    if not rt.wait_start():
        return 0
    state = tare(SensorState()) if scen.sensor.tare_at_start else SensorState()
    sample = 0
    n = scen.n_steps
    current: tuple[PlantTruth, int] | None = None
    pending: list[tuple[PlantTruth, int]] = []
    while not rt.stop.is_set():
        if not pending:
            if lockstep:
                one = truths.wait()
                pending = [] if one is None else [one]
            else:
                assert wall is not None
                pending = wall.next()
            if not pending:
                continue
        got = pending.pop(0)
        if lockstep:  # one truth per step from the transport; measure what the link delivered
            tick = got[0].step
            step_link.offer(got[0].seq, tick, got)
            fresh_now = False
            for m in step_link.due(tick):
                if fresh.accept(m[0].seq):
                    current, fresh_now = m, True
            if not fresh_now:
                rt.counters["truth_reused"] += 1
            assert current is not None  # message 0 is never impaired
            truth, recv_ns = current
        else:
            truth, recv_ns = got
            tick = truth.step
        rt.step = tick
        if tick % decim == 0:
            for code in commands():
                rt.counters[f"command_{code}"] += 1
                if code == protocol.CMD_BIAS:
                    state = tare(state)
                elif code == protocol.CMD_CLEAR_BIAS:
                    state = clear_tare(state)
                elif code == protocol.CMD_RESET_COUNTER:
                    sample = 0
                rt.event("command", f"FT_CMD 0x{code:02x} applied at sample {sample}")
            noise = rng.standard_normal(6)
            state, counts, status, w = measure(state, truth.wrench_S, noise, params)
            a, b = protocol.encode_sample(counts, status, sample)
            sent_ns = time.monotonic_ns()
            try:
                if send_many is not None:  # the loopback hub: both frames in one write
                    send_many([a, b])
                else:
                    bus.send(a)
                    bus.send(b)
                rt.counters["can_frames_sent"] += 2  # analyse holds the log's CAN against it
            except can.CanError as exc:
                rt.counters["send_errors"] += 1
                rt.event("can_send_failed", str(exc), "warn")
            rt.publish("sensor/sample", SensorSample(
                step=tick, seq=rt.next_seq("sensor/sample"), send_ns=sent_ns,
                sample=sample, truth_seq=truth.seq, truth_recv_ns=recv_ns,
                counts=[int(c) for c in counts], status=int(status), wrench_S=w.tolist()),
                wire=False)
            if status & protocol.STATUS_SATURATED:
                rt.counters["saturated_samples"] += 1
            sample += 1
        if tick >= n:
            break
    rt.values["samples"] = float(sample)
    rt.counters["can_errors"] += can_in.errors
    return 0


def main(scen: SensorSetup, connect: str, can_spec: str, prefix: str = PREFIX) -> int:
    """Run the sensor process (its keys under ``prefix``); returns its exit code."""
    prio = node_priority(scen.run.clock, scen.run.rt_priority, 5)
    return run_node("sensor", connect, lambda rt: _loop(rt, scen, can_spec), prio, prefix)
