"""forcerig: Wen & Murphy (1991) position and force control of a PUMA 560 as a rig.

One installed package; its subpackages keep their own folders at the top of the
repository (setuptools ``package-dir`` in pyproject.toml maps them):

- ``forcerig.bus`` (``bus/``): transport -- Zenoh sessions, the wire schema, CAN, the
  clocks, link impairments, the node runtime;
- ``forcerig.plant`` (``plant/``): the DART PUMA 560 in contact with its environment;
- ``forcerig.sensor`` (``sensor/``): the wrist force/torque sensor and its CAN protocol;
- ``forcerig.controller`` (``controller/``): the paper's control laws and their theory;
- ``forcerig.rig`` (``rig/``): scenarios, the orchestrator, recording, analysis, the CLI;
- ``forcerig.scenarios`` (``scenarios/``): the scenario files, as package data.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("forcerig")
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"
