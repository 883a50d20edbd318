"""Virtual SocketCAN interfaces: bring them up, take them down, say what the kernel has.

``forcerig vcan up|down|status`` is a thin command over these functions. Bringing an
interface up needs root and a kernel with SocketCAN (``CONFIG_CAN``, the ``vcan``
module); where either is missing the error says so and what to do instead: the rig runs
on its loopback CAN hub without SocketCAN, and the test tier on vcan runs inside a
microVM (docs/tests.md, "Tests on vcan").
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
from dataclasses import dataclass
from pathlib import Path

from forcerig.bus.can.canbus import vcan_available
from forcerig.errors import BusError, ConfigError

_NAME_RE = re.compile(r"^([A-Za-z_.-]*[A-Za-z_.-])(\d+)$")

HOW_TO = ("without SocketCAN the rig uses its loopback CAN hub (the default); the vcan test "
          "tier runs in a microVM instead: install qemu-system-x86, linux-image-amd64, "
          "busybox-static and can-utils (apt) and virtme-ng (pip), then ./dev test")


@dataclass(frozen=True)
class KernelCan:
    """What this kernel offers for SocketCAN."""

    af_can: bool  # an AF_CAN raw socket can be opened (CONFIG_CAN, can-raw)
    vcan_module: bool  # the vcan driver is loaded or built in
    modules_dir: bool  # /lib/modules/<release> exists (so modprobe can load vcan)
    release: str

    @property
    def why_not(self) -> str:
        """'' if vcan can be had here, else why not."""
        if self.af_can and self.vcan_module:
            return ""
        if not self.af_can and not self.modules_dir:
            return (f"this kernel ({self.release}) has no SocketCAN (CONFIG_CAN unset: an "
                    "AF_CAN socket fails) and no /lib/modules to load it from")
        if not self.modules_dir and not self.vcan_module:
            return f"the vcan driver is not loaded and /lib/modules/{self.release} is missing"
        return ""


def kernel_can() -> KernelCan:
    """Probe the running kernel (never raises)."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
        af = True
    except (AttributeError, OSError):
        af = False
    release = os.uname().release
    return KernelCan(af_can=af, vcan_module=Path("/sys/module/vcan").exists(),
                     modules_dir=Path("/lib/modules", release).is_dir(), release=release)


def interface_names(first: str, count: int) -> list[str]:
    """``vcan0``, 2 -> [vcan0, vcan1]: names counting up from the first one's number."""
    if count < 1:
        raise ConfigError(f"must be >= 1, got {count}", key="option.count")
    m = _NAME_RE.match(first)
    if not m or len(first) > 15:
        raise ConfigError(f"expected an interface name ending in a number, at most 15 "
                          f"characters (e.g. vcan0), got {first!r}", key="option.name")
    stem, n = m.group(1), int(m.group(2))
    return [f"{stem}{n + i}" for i in range(count)]


def _run(cmd: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=False)


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        raise BusError(f"{tool} not found: install iproute2 / kmod (apt-get install iproute2 kmod)")
    return path


def exists(name: str) -> bool:
    """Whether a network interface of that name exists."""
    return Path("/sys/class/net", name).exists()


def up(names: list[str]) -> list[str]:
    """Load vcan and create and raise each interface (as root); what was done, per line."""
    if os.geteuid() != 0:
        raise BusError(f"bringing up {', '.join(names)} needs root (try: sudo forcerig vcan up); "
                       + HOW_TO)
    k = kernel_can()
    done = []
    if not k.af_can and shutil.which("modprobe") is None:  # no CAN and no way to load it
        raise BusError(f"{k.why_not or 'this kernel has no SocketCAN'}; " + HOW_TO)
    if not k.vcan_module:
        r = _run([_need("modprobe"), "vcan"])
        if r.returncode != 0:
            raise BusError(f"modprobe vcan failed: {r.stderr.strip() or r.stdout.strip()}; "
                           f"{k.why_not or 'the kernel has no vcan module'}; " + HOW_TO)
        done.append("loaded the vcan module")
    ip = _need("ip")
    for name in names:
        if not exists(name):
            r = _run([ip, "link", "add", "dev", name, "type", "vcan"])
            if r.returncode != 0:
                raise BusError(f"ip link add {name} type vcan failed: {r.stderr.strip()}; "
                               + HOW_TO)
            done.append(f"created {name}")
        r = _run([ip, "link", "set", "up", name])
        if r.returncode != 0:
            raise BusError(f"ip link set up {name} failed: {r.stderr.strip()}")
        if not vcan_available(name):
            raise BusError(f"{name} exists but is not an up CAN interface")
        done.append(f"{name} is up")
    return done


def down(names: list[str]) -> list[str]:
    """Delete each interface that exists (as root); what was done, per line."""
    if os.geteuid() != 0:
        raise BusError(f"taking down {', '.join(names)} needs root (try: sudo forcerig vcan down)")
    ip = _need("ip")
    done = []
    for name in names:
        if not exists(name):
            done.append(f"{name}: not there")
            continue
        r = _run([ip, "link", "del", name])
        if r.returncode != 0:
            raise BusError(f"ip link del {name} failed: {r.stderr.strip()}")
        done.append(f"deleted {name}")
    return done


def status(names: list[str]) -> tuple[bool, list[str]]:
    """(every named interface is up, report lines) -- works without root or CAN."""
    k = kernel_can()
    lines = [f"kernel {k.release}: AF_CAN sockets {'yes' if k.af_can else 'no'}, vcan driver "
             f"{'loaded' if k.vcan_module else 'not loaded'}, /lib/modules "
             f"{'present' if k.modules_dir else 'missing'}"]
    ok = True
    for name in names:
        if vcan_available(name):
            lines.append(f"{name}: up -- the rig uses socketcan:{name} by default")
        else:
            ok = False
            lines.append(f"{name}: {'down' if exists(name) else 'not there'}")
    if not ok:
        why = k.why_not
        lines.append(("cannot be had here: " + why + "; " + HOW_TO) if why else
                     "bring it up with: forcerig vcan up (as root)")
    return ok, lines
