"""A receiver stalled for 3 s still gets every message, once and in order, with the rig's
Zenoh settings (``tests/zenoh_stall.py``; shared memory off, ``forcerig.bus.wire.session``).

With Zenoh's shared memory on, the same stall made the receiver read later messages in
place of a run of earlier ones -- the realtime rig's log lost whole batches that way.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).with_name("zenoh_stall.py")


@pytest.mark.slow
def test_a_stalled_receiver_loses_nothing() -> None:
    out = subprocess.run([sys.executable, str(SCRIPT), "--size", "20000", "--rate", "300",
                          "--seconds", "6", "--stall", "3"],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    got = json.loads(out.splitlines()[-1])
    assert got["twice"] == [] and got["never"] == [], got
    assert got["runs"] == [[0, got["sent"] - 1]], got  # every one, in order
