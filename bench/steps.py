"""Benchmark: each node's step alone, in us, hot and after a 1 ms sleep.

The three nodes run in this one process, on fake runtimes that route what each
publishes to the others' inboxes (as JSON, decoded on the way in as the real inboxes do)
and put the sensor's CAN frames on a loopback hub of their own, so that the plant, the
sensor and the controller step through the demo's base case (approach, contact, force
control) as a lockstep chain would. Each node's step is timed on its own:

- plant: ``PlantNode.step`` (publish state and truth, take and gate the command, check it,
  step DART);
- sensor: ``SensorNode.sample`` (hold the truth, measure, encode and send two frames);
- controller: ``ControllerNode.take_can`` + ``answer`` (the frames, the law, the command).

It prints the median and p90 per node, hot (steps back to back) and with a 1 ms sleep
before each step (what a realtime loop does: on these vCPUs work after a sleep costs
2-7x more), so a regression shows without a realtime run. No Zenoh here: the cost of a
put and of a wake-up is the transport's, measured by bench/floor.py and bench/realtime.py.

    .venv/bin/python bench/steps.py [--steps 3000] [--scenario scenarios/demo.toml]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


class FakeInbox:
    """An inbox fed in-process: payloads decoded as the real one decodes them."""

    def __init__(self, kind: type) -> None:
        self.kind = kind
        self.queue: list[bytes] = []

    def poll(self) -> Iterator[tuple[Any, int]]:
        while self.queue:
            yield self.kind.from_json(self.queue.pop(0)), time.monotonic_ns()

    def wait(self, timeout: float | None = None) -> tuple[Any, int] | None:
        if not self.queue:
            return None
        return self.kind.from_json(self.queue.pop(0)), time.monotonic_ns()


class FakeRuntime:
    """What a node's loop uses of bus.runtime.node.NodeRuntime, without Zenoh: ``publish``
    encodes and logs as the real one does and hands the payload to the subscribers."""

    def __init__(self, name: str, routes: dict[str, list[FakeInbox]]) -> None:
        self.name = name
        self.stop = threading.Event()
        self.counters: Counter[str] = Counter()
        self.values: dict[str, float] = {}
        self.step = -1
        self._seq: Counter[str] = Counter()
        self._routes = routes
        self._log: list[tuple[str, bytes]] = []
        self._closers: list[Callable[[], None]] = []

    def next_seq(self, topic: str) -> int:
        s = self._seq[topic]
        self._seq[topic] = s + 1
        return s

    def publish(self, topic: str, msg: Any, *, wire: bool = True) -> None:
        payload = msg.to_json()
        if wire:
            for box in self._routes.get(str(topic), []):
                box.queue.append(payload)
        self._log.append((topic, payload))
        if len(self._log) > 30:
            from forcerig.bus.wire.schema import pack_log

            pack_log(self._log)
            self._log = []

    def inbox(self, topic: Any, stamped: bool = False) -> FakeInbox:
        """An input on ``topic`` (a ``bus.wire.schema.Topic``: its name and its messages' type)."""
        box = FakeInbox(topic.type)
        self._routes.setdefault(str(topic), []).append(box)
        return box

    def event(self, kind: str, detail: str = "", severity: str = "info") -> None:
        self.counters[f"event_{kind}"] += 1

    def on_close(self, fn: Callable[[], None]) -> None:
        self._closers.append(fn)

    def close(self) -> None:
        for fn in reversed(self._closers):
            fn()


def measure(steps: int, scenario: str, gap: float) -> dict[str, list[float]]:
    """One chain of ``steps`` steps; us per step of each node (a ``gap`` s sleep before
    each node's step when > 0)."""
    from forcerig.controller.node import ControllerNode
    from forcerig.plant.node import PlantNode
    from forcerig.rig import scenario as scen_mod
    from forcerig.sensor.node import SensorNode

    scen = scen_mod.load(scenario, {"run.clock": "realtime", "run.duration": steps * 1e-3})
    if scen.variants:
        scen = scen_mod.variant(scen, next(iter(scen.variants)))
    routes: dict[str, list[FakeInbox]] = {}
    rts = {n: FakeRuntime(n, routes) for n in ("plant", "sensor", "controller")}
    out: dict[str, list[float]] = {"plant": [], "sensor": [], "controller": []}
    # the CAN hub in a bus process of its own, as in the rig (in this one, its relay thread
    # would share the GIL with the steps it relays for)
    bus = subprocess.Popen([sys.executable, "-m", "forcerig.bus.busproc", "--no-zenoh",
                            "--can-hub"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           text=True, start_new_session=True)
    try:
        assert bus.stdout is not None
        words = bus.stdout.readline().split()
        if words[:1] != ["CANHUB"]:
            raise SystemExit(f"the CAN hub did not start (said {words})")
        spec = f"loopback:{words[1]}"
        plant = PlantNode(rts["plant"], scen)
        sensor = SensorNode(rts["sensor"], scen, spec)
        controller = ControllerNode(rts["controller"], scen, spec)
        while bus.stdout.readline().split() != ["CLIENTS", "2"]:
            pass
        truths, states = sensor.truths, controller.state_in
        wall = controller.state_end.wall
        assert wall is not None and sensor.end.wall is not None
        clock = time.perf_counter_ns
        try:
            for k in range(steps):
                if gap:
                    time.sleep(gap)
                t0 = clock()
                go = plant.step(k)
                out["plant"].append((clock() - t0) / 1e3)
                if not go:
                    break
                for got in sensor.end.wall.take():
                    if gap:
                        time.sleep(gap)
                    t0 = clock()
                    sensor.sample(got)
                    out["sensor"].append((clock() - t0) / 1e3)
                deadline = time.monotonic() + 1.0  # the hub relays them in its process
                while controller.can_in._poll is not None and \
                        not controller.can_in._poll.poll(0) and time.monotonic() < deadline:
                    time.sleep(0)
                fresh = wall.take()
                if fresh:
                    if gap:
                        time.sleep(gap)
                    t0 = clock()
                    controller.take_can()
                    state, recv_ns = fresh[-1]
                    controller.answer(state, recv_ns, state.step)
                    out["controller"].append((clock() - t0) / 1e3)
            assert not truths.queue and not states.queue
        finally:
            for rt in rts.values():
                rt.close()
    finally:
        os.killpg(bus.pid, signal.SIGINT)  # ours, by PID
        try:
            bus.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(bus.pid, signal.SIGKILL)
            bus.wait()
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=3000, help="plant steps per chain")
    p.add_argument("--scenario", default=str(ROOT / "scenarios" / "demo.toml"),
                   help="scenario (its first variant; default the demo's direct K_F 0.5)")
    args = p.parse_args()
    rows = {}
    for label, gap in (("hot", 0.0), ("after a 1 ms sleep", 0.001)):
        rows[label] = measure(args.steps, args.scenario, gap)
        n = len(rows[label]["plant"])
        print(f"{label}: {n} steps", flush=True)
    print(f"\n{'node':12s} {'hot p50':>9s} {'hot p90':>9s} {'slept p50':>10s} "
          f"{'slept p90':>10s}   (us per step)")
    for node in ("plant", "sensor", "controller"):
        hot, cold = rows["hot"][node], rows["after a 1 ms sleep"][node]
        print(f"{node:12s} {statistics.median(hot):9.1f} {np.percentile(hot, 90):9.1f} "
              f"{statistics.median(cold):10.1f} {np.percentile(cold, 90):10.1f}")
    tot_hot = sum(statistics.median(rows["hot"][n]) for n in rows["hot"])
    tot_cold = sum(statistics.median(rows["after a 1 ms sleep"][n]) for n in rows["hot"])
    print(f"{'all':12s} {tot_hot:9.1f} {'':9s} {tot_cold:10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
