"""forcerig.bus: the transport, in its parts.

- ``wire/``: the Zenoh session and the wire schema;
- ``can/``: the CAN bus by spec, the loopback hub, vcan;
- ``links/``: the link impairments, their receiving and sending ends;
- ``runtime/``: the node runtime, its mailbox, the inproc transport;
- ``timing/``: the clocks and scheduling;
- ``config.py``: the run's and the links' configuration; ``busproc.py``: the bus process
  (the Zenoh router and the loopback CAN hub).

Their order of layers (``pyproject.toml``, checked by ``tests/test_architecture.py``):
busproc over runtime over config over links and CAN over wire and timing.
"""
