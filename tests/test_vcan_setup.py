"""``forcerig vcan``: names, status, and the errors that say what to do (any kernel)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from forcerig.bus.can import vcan
from forcerig.errors import BusError, ConfigError


def test_interface_names_count_up_from_the_first() -> None:
    assert vcan.interface_names("vcan0", 1) == ["vcan0"]
    assert vcan.interface_names("vcan3", 3) == ["vcan3", "vcan4", "vcan5"]
    assert vcan.interface_names("can_bus9", 2) == ["can_bus9", "can_bus10"]
    for bad in ("vcan", "7", "vcan0/x", "averyveryverylongname0"):
        with pytest.raises(ConfigError) as info:
            vcan.interface_names(bad, 1)
        assert info.value.key == "option.name"  # the CLI says --name (below)
    with pytest.raises(ConfigError) as info:
        vcan.interface_names("vcan0", 0)
    assert info.value.key == "option.count"


def test_status_reports_the_kernel_and_each_interface() -> None:
    ok, lines = vcan.status(["vcan0"])
    k = vcan.kernel_can()
    assert lines[0].startswith(f"kernel {k.release}: AF_CAN sockets")
    if ok:
        assert "vcan0: up" in lines[1]
    else:
        assert lines[1].startswith("vcan0: ")
        assert "forcerig vcan up" in lines[-1] or "microVM" in lines[-1]


@pytest.mark.skipif(vcan.kernel_can().af_can, reason="this kernel has SocketCAN")
def test_up_on_a_kernel_without_can_says_why_and_what_to_do() -> None:
    with pytest.raises(BusError) as info:
        vcan.up(["vcan0"])
    msg = str(info.value)
    assert "loopback CAN hub" in msg and "microVM" in msg


def test_cli_vcan_status_and_bad_arguments(tmp_path) -> None:
    def forcerig(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "vcan", *args],
                              cwd=tmp_path,
                              capture_output=True, text=True, timeout=60)

    r = forcerig("status")
    assert r.returncode in (0, 1) and "kernel" in r.stdout
    r = forcerig("up", "--name", "can")
    assert r.returncode == 2 and "--name" in r.stderr
    r = forcerig("sideways")
    assert r.returncode == 2 and "up, down, status" in r.stderr.replace("'", "")
