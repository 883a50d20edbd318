"""The inproc transport: a lockstep run's three nodes stepped in this one process.

A lockstep run is deterministic: what each node computes at a step is a function of the
seed and of what the links have delivered by that step, never of when a message came.
Over Zenoh the run pays three process hops per step for nothing else. Here the plant,
the sensor and the controller -- the same node classes, built as their processes build
them -- are stepped in the lockstep order on one thread:

1. the plant's first half of step k (``PlantNode.begin``): state k and truth k published;
2. the sensor takes the truths published (``SensorNode.sample``): on a sample's step it
   measures, encodes the two DBC frames and sends them on the run's CAN bus;
3. the controller's tick k (``ControllerNode.lockstep_input`` and ``answer``): state k
   through the state link's receiving end, the F/T frames off the bus, decoded as off
   any bus, through the CAN link's, then the law and the command;
4. the plant's second half (``PlantNode.advance``): the command of tick k - d through the
   command link's receiving end, the gate, the world's step.

What carries the messages is ``bus.runtime.inproc``: each message is encoded to its JSON as on
the wire, and decoded by the receiver's inbox; the CAN bus is one in this process
(``bus.runtime.inproc.InprocCanBus``), the frames byte for byte the sensor's. Every message and
frame goes to the same recorder as a run over Zenoh, in the same MCAP layout, so
``analyse``, ``export ros2`` and Foxglove read the log unchanged; its ``forcerig``
metadata says ``transport: inproc``. No Zenoh session, no router, no CAN hub, no child process.

:func:`launch` runs a scenario on the transport a :class:`~rig.launch.setup.Setup` names.
"""

from __future__ import annotations

import itertools
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from tqdm import tqdm

from forcerig.bus.can.canbus import open_can
from forcerig.bus.runtime.inproc import Hub, InprocRuntime
from forcerig.bus.runtime.node import body_crashed, body_ended
from forcerig.bus.wire import schema
from forcerig.bus.wire.schema import Event
from forcerig.errors import ConfigError, LawError, RigError
from forcerig.rig import scenario
from forcerig.rig.launch.armcheck import check_arm_models
from forcerig.rig.launch.orchestrator import (
    CanRecording,
    Orchestrator,
    RunResult,
    TerminatedError,
    exit_cause,
    new_recorder,
    run_signals,
    write_metadata,
)
from forcerig.rig.launch.setup import NODES, Setup

if TYPE_CHECKING:
    from forcerig.controller.node import ControllerNode
    from forcerig.plant.node import PlantNode
    from forcerig.rig.recording.recorder import LiveSink, Recorder
    from forcerig.rig.scenario import Scenario
    from forcerig.sensor.node import SensorNode

#: The CAN bus's name in an inproc log (``can/inproc``).
CAN_NAME = "inproc"
#: Why a realtime run cannot be inproc: said, with exit 2, to whoever asks for one.
REALTIME_REFUSED = ("--transport inproc runs lockstep only: a realtime run measures the "
                    "transport's latency, which is what the distributed rig is for (drop "
                    "--transport inproc, or run with --clock lockstep)")
PROGRESS_EVERY = 200  # steps between updates of the progress bar
_RUNS = itertools.count()  # this process's inproc runs: each its own virtual CAN channel


def check_inproc(scen: Scenario) -> None:
    """Refuse a scenario the inproc transport cannot run (ConfigError, exit 2)."""
    if scen.run.clock != "lockstep":
        raise ConfigError(f"run.clock {scen.run.clock}: {REALTIME_REFUSED}")


class InprocRun:
    """One lockstep run of a scenario, its three nodes stepped in this process."""

    def __init__(self, scen: Scenario, out: Path, *, prefix: str = schema.PREFIX,
                 progress: bool = True, log: TextIO = sys.stderr,
                 live: LiveSink | None = None) -> None:
        check_inproc(scen)
        self.scen = scen
        self.out = out
        self.prefix = prefix
        self.progress = progress
        self.log = log
        self.live = live
        self.logdir = out.with_suffix(".logs")  # each node's output, as the rig keeps it
        self.events: list[Event] = []
        self.codes: dict[str, int] = {}
        self.where = "plant"  # the node being stepped (the one that crashed, if one does)
        self.steps = 0  # plant steps run
        self.loop_s = 0.0  # wall time of the stepping loop alone (no set-up, no close), s

    def run(self) -> RunResult:
        """Run the scenario; the log is finished whatever happens; never raises for a
        node's failure (its exit code and its error event say it, as over Zenoh)."""
        t0 = time.monotonic()
        failure = ""
        recorder, _ = new_recorder(self.scen, self.out, self.prefix, self.live)
        channel = f"forcerig-inproc-{os.getpid()}-{next(_RUNS)}"
        spec = f"inproc:{channel}"
        write_metadata(recorder, self.scen, can=CAN_NAME, prefix=self.prefix,
                       transport="inproc", router="none")
        event_key = schema.key(f"{schema.EVENT}/", self.prefix)

        def sink(key: str, payload: bytes) -> None:
            recorder.on_zenoh(key, payload)
            if key.startswith(event_key):
                self.events.append(Event.from_json(payload))

        self.logdir.mkdir(parents=True, exist_ok=True)
        outs = {n: (self.logdir / f"{n}.log").open("w") for n in NODES}
        hub = Hub(sink, self.prefix)
        rts = {n: InprocRuntime(n, hub, outs[n]) for n in NODES}
        can_rec = CanRecording(open_can(spec), spec, CAN_NAME)
        with run_signals() as shield:
            try:
                self._run(rts, spec, can_rec, recorder)
            except KeyboardInterrupt:
                failure = "interrupted (Ctrl-C)"
            except TerminatedError:
                failure = "terminated (SIGTERM)"
            except (RigError, OSError) as exc:
                failure = f"{type(exc).__name__}: {exc}"
            finally:
                shield()
                for n in NODES:
                    rts[n].close()  # each node's clean-ups (its CAN bus), then its Stats
                try:
                    can_rec.take(recorder)
                finally:
                    can_rec.close()
                    for f in outs.values():
                        f.close()
                failure = failure or self._failure()
                if failure:
                    recorder.metadata("failure", {"reason": failure})
                recorder.close()
        law = [e.detail for e in self.events if e.kind == "law_error"]
        return RunResult(self.out, not failure, CAN_NAME, "", time.monotonic() - t0, failure,
                         dict(recorder.counts), list(self.events), recorder.missing,
                         law[0] if law else "")

    def _failure(self) -> str:
        """Why the run failed, as the orchestrator says it of a child ("": it did not)."""
        errors = [e for e in self.events if e.severity == "error"]
        if errors:
            e = errors[0]
            return f"{e.node} reported {e.kind}: {e.detail}"
        for name, code in self.codes.items():
            if code != 0:
                return f"{name} {exit_cause(code)} (its output: {self.logdir / name}.log)"
        return ""

    def _run(self, rts: dict[str, InprocRuntime], spec: str, can_rec: CanRecording,
             recorder: Recorder) -> None:
        """Build the three nodes as their processes do, step them, end each as its
        process ends (an exit code, a ``done`` event or the error that stopped it; a node
        that could not be built has none: it never ran)."""
        from forcerig.controller.node import ControllerNode, law_failed
        from forcerig.plant.node import PlantNode
        from forcerig.sensor.node import SensorNode

        scen = self.scen
        bar = tqdm(total=scen.n_steps, unit="step", disable=not self.progress, file=self.log,
                   desc=f"{scen.run.id} lockstep inproc", mininterval=0.5, dynamic_ncols=True)
        live = {"plant": True, "sensor": True, "controller": True}
        ends: dict[str, Callable[[], int]] = {}
        k = 0
        t0 = time.perf_counter()
        try:
            self.where = "plant"
            plant = PlantNode(rts["plant"], scen)
            ends["plant"] = lambda: plant.finish(k)
            self.where = "sensor"
            sensor = SensorNode(rts["sensor"], scen, spec)
            ends["sensor"] = sensor.finish
            self.where = "controller"
            controller = ControllerNode(rts["controller"], scen, spec)
            ends["controller"] = lambda: 0
            k = self._steps(plant, sensor, controller, can_rec, recorder, bar, live)
        except LawError as exc:
            self.codes["controller"] = law_failed(rts["controller"], exc)
        except (KeyboardInterrupt, TerminatedError, RigError):
            raise
        except Exception as exc:  # a node's bug: said as its process would say it
            if self.where == "recorder":
                raise RigError(f"recording the run failed: {type(exc).__name__}: {exc}") \
                    from exc
            self.codes[self.where] = body_crashed(rts[self.where], exc)
        finally:
            self.loop_s = time.perf_counter() - t0
            self.steps = k
            bar.close()
        for name, end in ends.items():
            if name not in self.codes:
                self.codes[name] = body_ended(rts[name], end())

    def _steps(self, plant: PlantNode, sensor: SensorNode, controller: ControllerNode,
               can_rec: CanRecording, recorder: Recorder, bar: tqdm,
               live: dict[str, bool]) -> int:
        """The lockstep loop (the module's doc); the step the run ended at."""
        timeout = self.scen.plant.lockstep_timeout
        truths = sensor.truths
        k = 0
        told = 0
        while True:
            self.where = "plant"
            go = plant.begin(k)
            if live["sensor"]:
                self.where = "sensor"
                for got in truths.poll():
                    if not sensor.sample(got):
                        live["sensor"] = False
                        break
            if live["controller"]:
                self.where = "controller"
                held = controller.lockstep_input(k, timeout)
                if held is not None and not controller.answer(held[0], held[1], k):
                    live["controller"] = False
            self.where = "recorder"
            can_rec.take(recorder)
            recorder.tick()
            if not go:
                return k
            self.where = "plant"
            plant.advance(k)
            k += 1
            if k - told >= PROGRESS_EVERY:
                bar.update(k - told)
                told = k


_SAID: set[str] = set()  # the arms whose description this process has printed


def launch(scen: Scenario, out: Path, setup: Setup | None = None, *, progress: bool = True,
           live: LiveSink | None = None) -> RunResult:
    """One run of ``scen`` on the transport ``setup`` names: over Zenoh (the
    :class:`~rig.launch.orchestrator.Orchestrator`) or in this process (:class:`InprocRun`)."""
    setup = setup or Setup()
    spec = scenario.arm(scen)
    check_arm_models(spec)  # a user's arm: DART and Pinocchio must agree
    if not spec.is_puma and spec.digest not in _SAID:  # the paper's arm goes without saying
        print(f"[rig] {spec.describe()}", file=sys.stderr, flush=True)
        _SAID.add(spec.digest)  # once a process: a row's variants run the same arm
    if setup.transport == "inproc":
        return InprocRun(scen, out, prefix=setup.prefix, progress=progress, live=live).run()
    return Orchestrator(scen, out, setup, progress=progress, live=live).run()
