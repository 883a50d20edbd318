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

from forcerig.bus.can.canbus import CanInput, open_can
from forcerig.bus.links.linkrx import ReceivingEnd, receiving_end, stamps_arrivals
from forcerig.bus.runtime.node import NodeRuntime, loop_scheduling, run_node
from forcerig.bus.timing.clock import steps_per
from forcerig.bus.wire.schema import PREFIX, SAMPLE, TRUTH, PlantTruth, SensorSample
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


class SensorNode:
    """The sensor process's loop over a runtime: :meth:`sample` is one plant truth taken.

    :meth:`run` takes the truths as the clock gives them (lockstep: one per step, from
    the transport; realtime: what the network delivered) and hands each to
    :meth:`sample`; ``bench/steps.py`` times :meth:`sample` alone, on a fake runtime.
    """

    def __init__(self, rt: NodeRuntime, scen: SensorSetup, can_spec: str) -> None:
        self.rt = rt
        self.scen = scen
        self.params = params_from(scen)
        self.decim = steps_per(scen.sensor.rate_hz, scen.run.dt)
        self.rng = np.random.default_rng([scen.run.seed, SEED_STREAM])
        self.lockstep = scen.run.clock == "lockstep"
        # the truth link is impaired at the plant's egress in realtime: no stamp needed here
        self.truths = rt.inbox(TRUTH, stamped=stamps_arrivals(
            "truth", scen.link.impairments["truth"], self.lockstep))
        self.end: ReceivingEnd[PlantTruth] = receiving_end(  # an older truth is never measured
            "truth", scen.link.impairments["truth"], scen.run.seed, scen.run.dt,
            self.lockstep, self.truths, rt.counters, rt.stop, reused="truth_reused")
        rt.on_close(self.end.close)
        self.bus = open_can(can_spec)
        rt.on_close(self.bus.shutdown)
        self.can_in = CanInput(self.bus)
        self._send_many = getattr(self.bus, "send_many", None)
        self.state = tare(SensorState()) if scen.sensor.tare_at_start else SensorState()
        self.count = 0  # samples sent (the frames' counter, unwrapped)
        self.n = scen.n_steps

    def _commands(self) -> list[int]:
        """FT_CMD codes on the bus since the last sample (taken on the loop's thread)."""
        codes = []
        for msg, _ in self.can_in.drain():
            if msg.arbitration_id != protocol.FT_CMD_ID:
                continue
            code = protocol.decode_command(msg)
            if code is None:
                self.rt.counters["bad_commands"] += 1
            else:
                codes.append(code)
        return codes

    def sample(self, got: tuple[PlantTruth, int]) -> bool:
        """Take one truth from the transport (and, on a sample's step, measure and send);
        False once the run's last step is done."""
        used_ns = time.monotonic_ns()
        rt = self.rt
        if self.lockstep:  # one truth per step from the transport; measure what the link has
            tick = got[0].step
            self.end.offer(got, tick)
            self.end.hold(tick)
            assert self.end.held is not None  # message 0 is never impaired
            truth, recv_ns = self.end.held
        else:
            truth, recv_ns = got
            tick = truth.step
        rt.step = tick
        if tick % self.decim == 0:
            self._measure(tick, truth, recv_ns, used_ns)
        return tick < self.n

    def _measure(self, tick: int, truth: PlantTruth, recv_ns: int, used_ns: int) -> None:
        rt, state = self.rt, self.state
        for code in self._commands():
            rt.counters[f"command_{code}"] += 1
            if code == protocol.CMD_BIAS:
                state = tare(state)
            elif code == protocol.CMD_CLEAR_BIAS:
                state = clear_tare(state)
            elif code == protocol.CMD_RESET_COUNTER:
                self.count = 0
            rt.event("command", f"FT_CMD 0x{code:02x} applied at sample {self.count}")
        noise = self.rng.standard_normal(6)
        state, counts, status, w = measure(state, truth.wrench_S, noise, self.params)
        self.state = state
        a, b = protocol.encode_sample(counts, status, self.count)
        sent_ns = time.monotonic_ns()
        try:
            if self._send_many is not None:  # the loopback hub: both frames in one write
                self._send_many([a, b])
            else:
                self.bus.send(a)
                self.bus.send(b)
            rt.counters["can_frames_sent"] += 2  # analyse holds the log's CAN against it
        except can.CanError as exc:
            rt.counters["send_errors"] += 1
            rt.event("can_send_failed", str(exc), "warn")
        rt.publish(SAMPLE, SensorSample(
            step=tick, seq=rt.next_seq(SAMPLE), send_ns=sent_ns,
            sample=self.count, truth_seq=truth.seq, truth_recv_ns=recv_ns,
            counts=counts.tolist(), status=int(status), wrench_S=w.tolist(),
            truth_used_ns=used_ns), wire=False)
        if status & protocol.STATUS_SATURATED:
            rt.counters["saturated_samples"] += 1
        self.count += 1

    def warm(self) -> None:
        """Run a sample's code before the run, on a state, noise and counter of its own
        (the run's are not touched): a process's first calls cost what no later one does,
        and at the run's start every node makes them at once (see ``PlantNode.warm``)."""
        noise = np.random.default_rng(0).standard_normal(6)
        for counter in range(2):
            _, counts, status, _ = measure(SensorState(), np.zeros(6), noise, self.params)
            protocol.encode_sample(counts, status, counter)

    def run(self) -> int:
        """Say ready, wait for the start, take truths until the run ends; the exit code."""
        rt = self.rt
        if not self.lockstep:
            self.warm()
        rt.ready()
        if not rt.wait_start():
            return 0
        pending: list[tuple[PlantTruth, int]] = []
        while not rt.stop.is_set():
            if not pending:
                if self.lockstep:
                    one = self.truths.wait()
                    pending = [] if one is None else [one]
                else:
                    assert self.end.wall is not None
                    pending = self.end.wall.next()
                if not pending:
                    continue
            if not self.sample(pending.pop(0)):
                break
        return self.finish()

    def finish(self) -> int:
        """The run's figures into the node's Stats; the exit code."""
        self.rt.values["samples"] = float(self.count)
        self.rt.counters["can_errors"] += self.can_in.errors
        return 0


def main(scen: SensorSetup, connect: str, can_spec: str, prefix: str = PREFIX) -> int:
    """Run the sensor process (its keys under ``prefix``); returns its exit code."""
    prio = loop_scheduling(scen.run, 5)
    return run_node("sensor", connect, lambda rt: SensorNode(rt, scen, can_spec).run(), prio,
                    prefix)
