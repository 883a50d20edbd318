"""The plant process: the DART arm (the PUMA 560 by default) in its environment, stepped
by the rig's clock.

Each step it publishes the joint state (to the controller) and the truth (true wrist
wrench, contact, disturbance: to the sensor and the log), applies the latest torque
command with a zero-order hold, and steps the world. Commands that are not finite or
absurdly large are refused (never integrated) and reported; commands above the joint
torque limits are saturated and counted. When commands stop arriving, a watchdog holds
the arm with gravity compensation plus damping and says so.

lockstep: the command of controller tick k - d (d = ``link.command_delay``) is awaited
before step k; with an impaired command link it becomes usable only after its network
delay (in whole steps), and until a fresher one is due the command in force is held
(zero-order hold, counted as ``command_reused``). realtime: steps are paced at 1/dt on
the wall clock and the newest command is used, however late -- the log says how late.
Either way a command older than one already applied (reordered) or the same one again
(duplicated) is counted and never applied, and a command computed from a state older
than ``plant.stale_command`` is stale: counted (``commands_stale``) and the arm is held.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import dartpy as dart
import numpy as np
from numpy.typing import NDArray

from forcerig.arm import arm_of
from forcerig.bus.links.linkrx import ReceivingEnd, make_impairer, receiving_end
from forcerig.bus.links.linktx import SPIN_NS, Egress
from forcerig.bus.runtime.mailbox import ByStep
from forcerig.bus.runtime.node import NodeRuntime, loop_scheduling, run_node
from forcerig.bus.timing.clock import make_clock
from forcerig.bus.wire.schema import (
    COMMAND,
    PREFIX,
    STATE,
    TRUTH,
    Command,
    JointState,
    M,
    PlantTruth,
    Topic,
)
from forcerig.plant.config import PlantSetup
from forcerig.plant.disturbance import disturbance_force
from forcerig.plant.environment import Environment, build_environment
from forcerig.plant.gate import HOLD_NONE, Gate
from forcerig.plant.model import Arm, load_arm, true_wrench_at_sensor
from forcerig.robot import cylinder_tool

Vec = NDArray[np.float64]


@dataclass
class StepResult:
    """What the plant measured after one step (the truth)."""

    in_contact: bool
    f_contact_W: Vec
    f_dist_W: Vec
    wrench_S: Vec
    tip_W: Vec
    p_dist_W: Vec


SLIP_EVENT_STEPS = 1000  # steps between two clock_slip events (the counter has every slip)

_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


def _world_point(body: dart.dynamics.BodyNode, offset: Vec) -> Vec:
    return np.asarray(body.getWorldTransform().multiply(offset), dtype=float)


#: Steps a realtime plant runs on a spare before the run (:meth:`PlantNode.warm`).
WARM_STEPS = 3


class Plant:
    """The simulated arm and environment, without any I/O."""

    def __init__(self, scen: PlantSetup) -> None:
        self.scen = scen
        self.world = dart.simulation.World()
        self.world.setTimeStep(scen.run.dt)
        self.world.setGravity(np.array([0.0, 0.0, -9.81]))
        tool = cylinder_tool(scen.plant.tool_mass, scen.plant.tool_length)
        self.arm: Arm = load_arm(self.world, tool, arm_of(scen.plant))
        self.n = self.arm.spec.n
        self.skel = self.arm.skeleton
        self.skel.setPositions(np.asarray(scen.plant.q0, dtype=float))
        self.skel.setVelocities(np.asarray(scen.plant.dq0, dtype=float))
        self.env: Environment = build_environment(self.world, scen.environment)
        self.dist_body, self.dist_offset = self.arm.point(scen.disturbance.point)
        self.tip_body, self.tip_offset = self.arm.point("tip")
        self.tau_limit = np.abs(np.asarray(self.skel.getForceUpperLimits(), dtype=float))
        self._inv_limit = 1.0 / self.tau_limit  # check_torque: |tau_i| / limit_i in one pass
        self._no_disturbance = scen.disturbance.kind == "none"
        # the disturbance often acts at the tip: then one transform serves both
        self._dist_is_tip = (self.dist_body.getName() == self.tip_body.getName()
                             and np.array_equal(self.dist_offset, self.tip_offset))
        self.hold_damping = np.asarray(scen.plant.hold_damping, dtype=float)
        self.last = StepResult(False, np.zeros(3), np.zeros(3), np.zeros(6), self.tip(),
                               self.dist_point())

    def q(self) -> Vec:
        """Joint positions, rad."""
        return np.asarray(self.skel.getPositions(), dtype=float)

    def dq(self) -> Vec:
        """Joint velocities, rad/s."""
        return np.asarray(self.skel.getVelocities(), dtype=float)

    def tip(self) -> Vec:
        """True tool-tip position, world, m."""
        return _world_point(self.tip_body, self.tip_offset)

    def dist_point(self) -> Vec:
        """True position of the point the disturbance acts on, world, m."""
        return _world_point(self.dist_body, self.dist_offset)

    def limit_hit(self, dq: list[float]) -> str:
        """Why the run must stop (contact force or joint speed over its limit), or ''.

        Plain floats: on 6- and 3-vectors numpy's call overhead is most of the cost.
        """
        fx, fy, fz = self.last.f_contact_W
        f = math.sqrt(fx * fx + fy * fy + fz * fz)
        if f > self.scen.plant.force_limit:
            return f"contact force {f:.0f} N over the limit {self.scen.plant.force_limit:g} N"
        v = max(max(dq), -min(dq))
        if v > self.scen.plant.speed_limit:
            return f"joint speed {v:.1f} rad/s over the limit {self.scen.plant.speed_limit:g}"
        return ""

    def hold_torque(self) -> Vec:
        """Watchdog torque: gravity compensation plus joint damping."""
        return np.asarray(self.skel.getGravityForces(), dtype=float) - self.hold_damping * self.dq()

    def check_torque(self, tau: list[float]) -> tuple[Vec | None, str]:
        """Validate a commanded torque: (torque to apply or None if refused, status)."""
        if len(tau) != self.n:
            return None, f"refused: not {self.n} finite numbers"
        t = np.asarray(tau, dtype=float)
        over = float((np.abs(t) * self._inv_limit).max())  # NaN if any is NaN (inf: inf)
        if not math.isfinite(over):
            return None, f"refused: not {self.n} finite numbers"
        if over > self.scen.plant.absurd_factor:
            return None, f"refused: absurd torque (> {self.scen.plant.absurd_factor:g} x limit)"
        if over > 1.0:
            return np.clip(t, -self.tau_limit, self.tau_limit), "saturated"
        return t, "ok"

    def step(self, tau: Vec, t: float) -> StepResult:
        """Apply ``tau`` and the disturbance at time ``t`` for one dt; read the truth."""
        if self._no_disturbance:  # DART clears external forces every step: nothing to set
            f_dist = _ZERO3
        else:
            f_dist = disturbance_force(self.scen.disturbance, t)
            self.dist_body.setExtForce(f_dist, self.dist_offset, False, True)
        self.env.apply_forces()
        self.skel.setForces(tau)
        self.world.step()
        touching, f_c = self.env.contact_force(self.world, self.arm.tool)
        tip = self.tip()
        self.last = StepResult(touching, f_c, f_dist, true_wrench_at_sensor(self.arm), tip,
                               tip if self._dist_is_tip else self.dist_point())
        return self.last


class PlantNode:
    """The plant process's loop over a runtime: :meth:`step` is one plant step.

    A step publishes the state and the truth, takes the command for this step (lockstep:
    the one of tick ``k - delay``, held; realtime: the newest arrived), gates it
    (``plant.gate``), checks it and steps the world. :meth:`run` paces the steps by the
    scenario's clock; ``bench/steps.py`` times :meth:`step` alone, on a fake runtime.
    """

    def __init__(self, rt: NodeRuntime, scen: PlantSetup) -> None:
        self.rt = rt
        self.scen = scen
        self.plant = Plant(scen)
        self.clock = make_clock(scen.run.clock, scen.run.dt)
        self.lockstep = not self.clock.realtime
        self.delay = scen.link.command_delay
        self.cmds = rt.inbox(COMMAND, stamped=True)  # polled at the step: its arrival apart
        # lockstep: commands by the tick that computed them; the command of tick j is
        # usable from step j + delay + its network delay
        self.by_tick: ByStep[Command] = ByStep()
        self.end: ReceivingEnd[Command] = receiving_end(
            "command", scen.link.impairments["command"], scen.run.seed, scen.run.dt,
            self.lockstep, self.cmds, rt.counters, rt.stop, reused="command_reused")
        rt.on_close(self.end.close)
        self.latest: tuple[Command, int] | None = None  # realtime: the newest fresh command
        self.gate: Gate[Command] = Gate(scen.run.dt, scen.plant.watchdog,
                                        scen.plant.stale_command)
        self.tau_applied = np.zeros(self.plant.n)
        self.cmd_info = (-1, -1, 0, 0)  # step, seq, arrived, first applied
        self.mode = "hold"
        self.held_for = HOLD_NONE  # why the arm was held at the previous step (plant.gate)
        self.delays: list[int] = []
        self.n = scen.n_steps
        self.diverged = False
        # realtime: the plant's own links (state, truth) impaired at its egress, each copy
        # sent when due by this loop (bus.links.linktx); lockstep: at their receivers, by steps
        self.egress: Egress[bytes] | None = None
        if not self.lockstep:
            for link, topic in (("state", str(STATE)), ("truth", str(TRUTH))):
                imp = make_impairer(scen.link.impairments[link], scen.run.seed, link)
                if imp is None:
                    continue
                if self.egress is None:
                    self.egress = Egress(rt.counters)
                    rt.on_close(self.egress.close)
                self.egress.add(link, imp, lambda p, t=topic: rt.put_wire(t, p))

    def _send(self, link: str, topic: Topic[M], msg: M, seq: int, now: int) -> None:
        """Publish ``msg`` now, or, on a link impaired at this egress, log it now and hold
        it until it is due."""
        eg = self.egress
        if eg is not None and link in eg:
            eg.offer(link, seq, self.rt.publish(topic, msg, wire=False), now)
        else:
            self.rt.publish(topic, msg)

    def _fetch_until(self, deadline: float) -> bool:
        got = self.cmds.wait(deadline - time.monotonic())
        if got is not None:
            self.by_tick.put(got[0].tick, *got)
        return got is not None

    def step(self, k: int) -> bool:
        """Plant step ``k``; False when the run ends here (its last step, a stop, a limit,
        or a state gone non-finite: then ``diverged`` is set and the node exits 1)."""
        return self.begin(k) and self.advance(k)

    def begin(self, k: int) -> bool:
        """Step ``k``'s first half: check the state, publish it and the truth; False when
        the run ends here (see :meth:`step`). The inproc driver (``rig.launch.inproc``)
        lets the sensor and the controller answer before :meth:`advance`."""
        rt, plant, scen = self.rt, self.plant, self.scen
        rt.step = k
        t = k * scen.run.dt
        q = plant.skel.getPositions().tolist()
        dq = plant.skel.getVelocities().tolist()
        if not math.isfinite(math.fsum(q) + math.fsum(dq)):  # NaN and inf propagate
            rt.event("diverged", f"non-finite joint state at step {k}", "error")
            self.diverged = True
            return False
        limit = plant.limit_hit(dq)
        if self.egress is not None:  # what falls due now, held at this egress, goes first
            self.egress.sleep_releasing(time.monotonic_ns() + SPIN_NS)
        now = time.monotonic_ns()
        cmd_info = self.cmd_info
        seq = rt.next_seq(STATE)
        self._send("state", STATE, JointState(
            step=k, t=t, seq=seq, send_ns=now, q=q,
            dq=dq, tau=self.tau_applied.tolist(), cmd_step=cmd_info[0], cmd_seq=cmd_info[1],
            cmd_recv_ns=cmd_info[2], mode=self.mode, cmd_used_ns=cmd_info[3]), seq, now)
        last = plant.last
        seq = rt.next_seq(TRUTH)
        self._send("truth", TRUTH, PlantTruth(
            step=k, t=t, seq=seq, send_ns=now,
            wrench_S=last.wrench_S.tolist(), tip_W=last.tip_W.tolist(),
            f_contact_W=last.f_contact_W.tolist(), f_dist_W=last.f_dist_W.tolist(),
            p_dist_W=last.p_dist_W.tolist(),
            in_contact=bool(last.in_contact), env_x=plant.env.displacement()), seq, now)
        if limit:
            # an unstable run ends here, with its log, before anything goes non-finite
            rt.counters["limit_stops"] += 1
            rt.event("limit_stop", f"{limit} at step {k}: run stopped as unstable", "warn")
            return False
        return not (k >= self.n or rt.stop.is_set())

    def advance(self, k: int) -> bool:
        """Step ``k``'s second half: take the command for it, gate and check it, step the
        world; True."""
        rt, plant, scen = self.rt, self.plant, self.scen
        t = k * scen.run.dt
        cmd: Command | None = None
        recv_ns = 0
        end = self.end
        if self.lockstep:
            delay = self.delay
            if k - delay >= 0:
                got = self.by_tick.wait_for(k - delay, self._fetch_until,
                                            time.monotonic() + scen.plant.lockstep_timeout)
                if got is None:
                    if rt.stop.is_set():
                        return False
                    rt.counters["watchdog_trips"] += 1
                    if self.mode != "hold":
                        rt.event("watchdog_trip", f"no command for state {k - delay} within "
                                 f"{scen.plant.lockstep_timeout:g} s", "warn")
                    end.held = None
                else:
                    end.offer(got, got[0].tick + delay)
            end.hold(k)
            if end.held is not None:
                cmd, recv_ns = end.held
        else:
            assert end.wall is not None
            for got in end.wall.take():
                self.latest = got
            cmd, recv_ns = self.latest if self.latest is not None else (None, 0)
        cmd, self.held_for, events = self.gate.admit(
            k, None if self.lockstep else time.monotonic_ns(), cmd, recv_ns, self.held_for,
            rt.counters)
        for kind, detail in events:
            rt.event(kind, detail, "warn")
        tau: Vec | None = None
        if cmd is not None:
            self.delays.append(k - cmd.step)
            tau, status = plant.check_torque(cmd.tau)
            if tau is None:
                rt.counters["torque_refused"] += 1
                rt.event("torque_refused", f"command for state {cmd.step}: {status}", "warn")
            elif status == "saturated":
                rt.counters["torque_saturated"] += 1
        if tau is None:  # no command, a late one, or a refused one: hold the arm
            self.held_for = self.held_for or HOLD_NONE
            tau = plant.hold_torque()
            new_mode = "hold"
            self.cmd_info = (-1, -1, 0, 0)
        else:
            new_mode = "run"
            assert cmd is not None
            if cmd.seq != self.cmd_info[1]:  # first applied now (the state says it once)
                self.cmd_info = (cmd.step, cmd.seq, recv_ns, time.monotonic_ns())
        if new_mode == "run" and self.mode == "hold" and k > self.delay:
            rt.event("watchdog_clear", "commands arrive again")
        self.mode = new_mode
        self.tau_applied = tau
        plant.step(tau, t)
        return True

    def warm(self) -> None:
        """Run a step's code before the run, on a plant of its own that is then thrown away.

        The first step of a process costs what no later one does (DART's and numpy's
        first calls): measured in realtime runs, the plant's step 0 took 0.8-1.9 ms of CPU
        against ~0.2 for the next, its world step alone 0.45-0.86 ms against 0.06, so step
        1 woke a period late (an overrun) in about one variant in ten. What the spare warms
        is the process's, not the plant's: a second world's first step costs what a warm
        one does. The run's plant is not touched. (The messages' encoder is warmed with the
        rest of the schema at ready: ``bus.wire.schema.warm``.)
        """
        spare = Plant(self.scen)
        for k in range(WARM_STEPS):
            hold = spare.hold_torque()
            tau, _ = spare.check_torque(hold.tolist())
            spare.step(hold if tau is None else tau, k * self.scen.run.dt)

    def run(self) -> int:
        """Say ready, wait for the start, step until the run ends; the node's exit code."""
        rt, clock = self.rt, self.clock
        if clock.realtime:
            self.warm()
        rt.ready(publishes=(STATE, TRUTH))
        if not rt.wait_start():
            return 0
        clock.start()
        k = 0
        told, tell_at = 0, 0  # slips said in events so far; the next step one may be said at
        while self.step(k):
            if clock.realtime:
                slips = clock.slips
                if self.egress is not None:  # the copies due before the next step (and
                    # just after its deadline: a delay of whole steps), each on time
                    self.egress.sleep_releasing(time.monotonic_ns() + clock.until_next_ns()
                                                + SPIN_NS)
                late = clock.wait_step()
                # a slip is said at once, then at most once per SLIP_EVENT_STEPS (with the
                # count since): a stalling host slips the clock hundreds of times a run, and
                # an event (a put and a line of output) each time is load when it hurts most
                if clock.slips > slips and k >= tell_at:
                    more = clock.slips - told - 1
                    rt.event("clock_slip", f"{late / 1e6:.0f} ms late (the plant was held up)"
                             + (f", {more} more slips since the last said" if more else "")
                             + ": the missed steps are given up, not run in a burst", "warning")
                    told, tell_at = clock.slips, k + SLIP_EVENT_STEPS
            else:
                clock.step += 1
            k += 1
            if k % 1000 == 0:
                rt.values["sim_time"] = k * self.scen.run.dt
        return self.finish(k)

    def finish(self, k: int) -> int:
        """The run ended at step ``k``: its figures into the node's Stats; the exit code
        (1 if the state went non-finite)."""
        if self.diverged:
            return 1
        self._report(k)
        return 0

    def _report(self, k: int) -> None:
        """The run's figures into the node's Stats."""
        rt, clock = self.rt, self.clock
        rt.values["steps"] = float(k)
        if self.delays:  # the age of the state each applied command answered, in steps
            arr = np.asarray(self.delays)
            rt.counters["late_commands"] = int(np.sum(arr > self.delay))
            rt.counters["commands_seen"] = len(self.delays)
            for d in range(0, 4):
                rt.counters[f"loop_delay_{d}"] = int(np.sum(arr == d))
            rt.counters["loop_delay_4plus"] = int(np.sum(arr >= 4))
            rt.values["late_fraction"] = float(np.mean(arr > self.delay))
        if clock.realtime:
            rt.counters["overruns"] = clock.overruns
            rt.counters["clock_slips"] = clock.slips
            rt.values["clock_slipped_s"] = clock.slipped_ns / 1e9
        if self.egress is not None:
            rt.values.update(self.egress.figures())


def main(scen: PlantSetup, connect: str, prefix: str = PREFIX) -> int:
    """Run the plant process until the scenario's duration or a stop; returns exit code.

    ``prefix`` heads the keys of the rig it belongs to (``forcerig node --prefix``).
    """
    prio = loop_scheduling(scen.run, 0, paced=True)
    return run_node("plant", connect, lambda rt: PlantNode(rt, scen).run(), prio, prefix,
                    stamp_arrivals=True)
