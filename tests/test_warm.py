"""A realtime node's warm-up runs its step's code on spare objects, never on the run's.

``PlantNode.warm``, ``SensorNode.warm`` and ``ControllerNode.warm`` run before a realtime
node says it is ready (a process's first step costs 4-10x a later one); these hold that
they run on a scenario of the paper's and leave what the run uses as it was.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from forcerig.controller.node import ControllerNode
from forcerig.controller.runner import LawRunner
from forcerig.plant.node import PlantNode
from forcerig.rig.scenario import load
from forcerig.sensor.node import SensorNode, params_from


def test_the_plant_warms_on_a_spare_world() -> None:
    scen = load("demo")
    node = SimpleNamespace(scen=scen, tau_applied=np.zeros(6))
    PlantNode.warm(node)  # type: ignore[arg-type]
    assert np.array_equal(node.tau_applied, np.zeros(6))


def test_the_sensor_warms_without_drawing_from_the_runs_noise() -> None:
    scen = load("demo")
    rng = np.random.default_rng([scen.run.seed, 0x5E])
    node = SimpleNamespace(params=params_from(scen), rng=rng)
    before = rng.bit_generator.state
    SensorNode.warm(node)  # type: ignore[arg-type]
    assert rng.bit_generator.state == before


def test_the_controller_warms_a_spare_law_and_leaves_the_runs_as_it_was() -> None:
    """The run's runner is untouched, and the arm model it shares with the spare gives,
    after the warm-up, what a fresh model gives (it is a function of q alone)."""
    scen = load("demo")
    runner = LawRunner(scen)
    ControllerNode.warm(SimpleNamespace(scen=scen, runner=runner))  # type: ignore[arg-type]
    assert runner.offset is None and runner._ft_count == 0 and not runner.f_meas.any()
    q = np.asarray(scen.plant.q0, dtype=float)
    dq = np.zeros(6)
    fresh = LawRunner(scen)
    a, b = runner.step(q, dq, 0), fresh.step(q, dq, 0)
    assert np.array_equal(a.tau, b.tau) and np.array_equal(a.err, b.err)
