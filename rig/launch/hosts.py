"""Network hosts for one run (``--hosts netns``): plant and controller apart.

A rig like this one leaves one machine: the plant on a simulation host, the controller
and its F/T sensor (with their CAN bus) on the controller's box, the router and the
recorder on the rig's host. ``Hosts`` builds that network on this machine out of Linux
network namespaces, for one run:

- ``plant`` and ``controller`` are network namespaces of their own; the **rig host** (the
  orchestrator, the recorder and by default the router) is this machine's own namespace;
- the three are joined by one LAN: a bridge in a fourth namespace (the ``switch``) and a
  veth link from each host to it, on a /24 of ``10.213.N.0`` chosen free here (the rig
  host ``.1``, the plant ``.2``, the controller ``.3``). Nothing is routed: the hosts
  reach each other on the LAN only, as two machines on one switch would;
- the CAN bus stays on the controller's host (a vcan made in its namespace, or the
  rig's loopback CAN hub run there): CAN does not cross hosts. The recorder's CAN logger
  joins that namespace (one thread of it, ``enter``), as a logger plugged into the
  controller's bus would.

Nothing outlives the run, however it ends. The namespaces have no name in
``/var/run/netns`` (no ``ip netns add``): each is held by one small process (its
*keeper*, ``unshare --net``, which waits for its stdin to close), and the kernel
removes a namespace, with every interface in it and the far ends of its veth links, once
its last process is gone. The keepers' stdin is a pipe from the orchestrator, so a
killed orchestrator closes it and they go; its nodes die with it
(``bus.runtime.node.die_with_parent``). ``down`` waits until the links are gone from this host.

Needs root (``CAP_NET_ADMIN``), ``ip`` (iproute2), ``unshare`` and ``nsenter``
(util-linux), and a kernel with veth and bridge; ``check_possible`` says what is missing.
"""

from __future__ import annotations

import ctypes
import ipaddress
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from forcerig.bus.links.impair import parse_field
from forcerig.errors import ConfigError, RigError

CLONE_NEWNET = 0x40000000  # setns(2)
SUBNET_PREFIX = "10.213"
"""The LAN is ``10.213.N.0/24`` for an ``N`` no interface or route of this host uses."""
HOST_NAMES = ("rig", "plant", "controller")
NODE_HOST = {"plant": "plant", "sensor": "controller", "controller": "controller"}
"""Which host each node runs on: the sensor is wired to the controller's CAN bus."""
ROUTER_HOSTS = HOST_NAMES
ATTACH_ENV = "FORCERIG_HOSTS"
"""Set for a command re-run on one of the hosts (``--recorder-host``): the file that
describes the hosts it runs among (``Hosts.spec``), made and removed by its parent."""
PR_SET_PDEATHSIG = 1
GONE_WAIT = 10.0  # s: the kernel removes a namespace's links asynchronously
KEEPER = ("ip link set lo up && echo 1 > /proc/sys/net/ipv6/conf/default/disable_ipv6 "
          "&& echo READY && exec cat >/dev/null")
"""The keeper's shell: loopback up, no IPv6 on new links (no router solicitations on the
LAN), ready; then it waits for its stdin to close."""


NETEM_FIELDS = ("delay", "jitter", "loss")
NETEM_DISTS = ("uniform", "normal")
"""The jitter distributions netem and the rig's model share (netem's pareto tables are
not the rig's Lomax)."""


@dataclass(frozen=True)
class Netem:
    """What the kernel's netem does to a host's link, both ways (``--netem plant.delay=..``)."""

    delay: float = 0.0  # s
    jitter: float = 0.0  # s: half-width (uniform) or std (normal), as the rig's --link
    jitter_dist: str = "uniform"
    loss: float = 0.0  # probability, each packet (TCP then sends it again: docs/hosts.md)

    def tc_args(self) -> list[str]:
        """The ``netem`` part of ``tc qdisc add ... root netem ...``."""
        args = ["netem", "delay", f"{self.delay * 1e3:g}ms"]
        if self.jitter:
            args.append(f"{self.jitter * 1e3:g}ms")
            if self.jitter_dist != "uniform":
                args += ["distribution", self.jitter_dist]
        if self.loss:
            args += ["loss", f"{self.loss * 100:g}%"]
        return args


def parse_netem_arg(arg: str, into: dict[str, Netem] | None = None) -> dict[str, Netem]:
    """``--netem HOST.FIELD=VALUE`` (``plant.delay=20ms``, ``plant.jitter=2ms:normal``,
    ``controller.loss=1%``) folded into ``into``; ConfigError naming the argument and what
    is allowed."""
    out = dict(into or {})
    head, sep, value = arg.partition("=")
    host, _, name = head.strip().partition(".")
    if not sep or host not in ("plant", "controller") or name not in NETEM_FIELDS:
        raise ConfigError(f"option.netem {arg}: expected HOST.FIELD=VALUE with HOST plant or "
                          f"controller and FIELD one of {', '.join(NETEM_FIELDS)} "
                          "(e.g. plant.delay=20ms, plant.jitter=2ms:normal, plant.loss=1%)")
    fields = parse_field(name, value, f"option.netem {head.strip()}")
    dist = fields.get("jitter_dist")
    if dist is not None and dist not in NETEM_DISTS:
        raise ConfigError(f"option.netem {arg}: jitter distribution {dist!r}; allowed with netem: "
                          f"{', '.join(NETEM_DISTS)}")
    cur = out.get(host, Netem())
    out[host] = Netem(**{**cur.__dict__, **fields})  # type: ignore[arg-type]
    return out


class HostsError(RigError):
    """The hosts' network could not be built (what failed, and the command)."""


@dataclass(frozen=True)
class Host:
    """One host of the run's network."""

    name: str
    address: str  # on the run's LAN
    interface: str  # its link to the LAN
    pid: int  # the keeper holding its namespace; 0 for the rig host (this machine's own)
    netns_inode: int  # the namespace's identity (``/proc/PID/ns/net``)

    @property
    def netns(self) -> str:
        """The namespace's path (``/proc/PID/ns/net``); '' for the rig host."""
        return f"/proc/{self.pid}/ns/net" if self.pid else ""


def check_possible() -> None:
    """Raise ConfigError naming what ``--hosts netns`` lacks here (root, the commands)."""
    if os.geteuid() != 0:
        raise ConfigError("option.hosts netns: needs root (it creates network namespaces and "
                          "veth links); run as root, or leave option.hosts out (loopback)")
    missing = [c for c in ("ip", "unshare", "nsenter") if shutil.which(c) is None]
    if missing:
        raise ConfigError(f"option.hosts netns: needs the commands {', '.join(missing)} "
                          "(Debian: iproute2, util-linux)")


def _ns_inode(pid: int) -> int:
    return os.stat(f"/proc/{pid or os.getpid()}/ns/net").st_ino


def _used_subnets() -> set[int]:
    """The ``N`` of every ``10.213.N.x`` address or route this host has."""
    out = subprocess.run(["ip", "-4", "-j", "route", "show", "table", "all"],
                         capture_output=True, text=True, check=False).stdout
    addrs = subprocess.run(["ip", "-4", "-j", "addr"], capture_output=True, text=True,
                           check=False).stdout
    used: set[int] = set()
    lan = ipaddress.ip_network(f"{SUBNET_PREFIX}.0.0/16")
    try:
        nets = [r.get("dst", "") for r in json.loads(out or "[]")]
        nets += [f"{a['local']}/{a['prefixlen']}" for i in json.loads(addrs or "[]")
                 for a in i.get("addr_info", [])]
    except (ValueError, KeyError, TypeError):
        nets = []
    for text in nets:
        try:
            net = ipaddress.ip_network(text, strict=False)
        except ValueError:
            continue  # "default", "local", ...
        if net.overlaps(lan):
            if net.prefixlen < 24:
                return set(range(1, 255))  # the whole /16 is taken: no LAN from it
            used.add(int(str(net.network_address).split(".")[2]))
    return used


def check_router_host(name: str) -> str:
    """One of :data:`ROUTER_HOSTS`, else a ConfigError naming the option."""
    if name not in ROUTER_HOSTS:
        raise ConfigError(f"option.router_host {name!r}: allowed: {', '.join(ROUTER_HOSTS)}")
    return name


class Hosts:
    """The run's hosts and their LAN: ``up()`` builds it, ``down()`` removes it."""

    def __init__(self, router_on: str = "rig") -> None:
        self.router_on = check_router_host(router_on)
        self.hosts: dict[str, Host] = {}
        self.subnet = ""
        self.tag = f"fr{os.getpid() % 100000}"  # this host's end of the LAN: frPID
        self._keepers: dict[str, subprocess.Popen[bytes]] = {}
        self.vcan = False  # a vcan0 was made on the controller's host
        self.netems: dict[str, Netem] = {}  # the kernel's netem on each host's link
        self.here = "rig"  # the host this process (the orchestrator, the recorder) is on
        self.attached = False  # made by another process, which removes them (attach)
        self._held: list[int] = []  # attached: the namespaces held open (their fds)

    # -- the commands ---------------------------------------------------------------
    def command(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` run on ``host`` (``nsenter`` into its namespace; as is on the rig host)."""
        h = self.hosts.get(host)
        pid = self._keepers[host].pid if host in self._keepers else (h.pid if h else 0)
        if not pid:
            return list(argv)
        return ["nsenter", f"--net=/proc/{pid}/ns/net", "--", *argv]

    def _ip(self, host: str, *args: str) -> None:
        argv = self.command(host, ["ip", *args])
        r = subprocess.run(argv, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            raise HostsError(f"option.hosts netns: `{' '.join(argv)}` failed: "
                             f"{(r.stderr or r.stdout).strip()}")

    def _keeper(self, name: str) -> int:
        p = subprocess.Popen(["unshare", "--net", "--", "sh", "-c", KEEPER],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, start_new_session=True)
        self._keepers[name] = p
        assert p.stdout is not None
        line = p.stdout.readline().decode().strip()
        if line != "READY":
            err = p.stderr.read().decode().strip() if p.stderr and p.poll() is not None else ""
            raise HostsError(f"option.hosts netns: the {name} namespace could not be made "
                             f"(unshare --net): {err or line or 'no answer'}")
        return p.pid

    # -- up and down ----------------------------------------------------------------
    def spec(self, here: str) -> dict[str, Any]:
        """What a process re-run on host ``here`` needs to use these hosts (``attach``):
        every host's address, interface, namespace and the PID that holds it (this
        process's for the rig host, whose namespace is this process's own)."""
        hosts = {n: {"address": h.address, "interface": h.interface,
                     "pid": h.pid or os.getpid(), "netns_inode": h.netns_inode}
                 for n, h in self.hosts.items()}
        return {"subnet": self.subnet, "tag": self.tag, "router_on": self.router_on,
                "here": here, "vcan": self.vcan, "hosts": hosts,
                "switch_pid": self._keepers["switch"].pid,
                "netem": {h: n.__dict__ for h, n in self.netems.items()}}

    @classmethod
    def attach(cls, path: str) -> Hosts:
        """The hosts another process made (its ``spec`` in the file at ``path``); this
        one only uses them: ``up`` and ``down`` do nothing.

        It holds each namespace open (the switch's too) for as long as it lives: killed,
        the process that made them takes their keepers with it, and the LAN must stay up
        while this one stops its nodes, which talk over it as they close.
        """
        try:
            spec = json.loads(Path(path).read_text())
            net = cls(spec["router_on"])
            net.subnet, net.tag, net.here = spec["subnet"], spec["tag"], spec["here"]
            net.vcan = bool(spec["vcan"])
            net.hosts = {n: Host(n, h["address"], h["interface"], int(h["pid"]),
                                 int(h["netns_inode"])) for n, h in spec["hosts"].items()}
            net.netems = {h: Netem(**n) for h, n in spec["netem"].items()}
            pids = [int(spec["switch_pid"])] + [h.pid for n, h in net.hosts.items()
                                                 if n != "rig"]
            # an open namespace file keeps the namespace; closed when this process ends
            net._held = [os.open(f"/proc/{pid}/ns/net", os.O_RDONLY) for pid in pids]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise HostsError(f"{ATTACH_ENV}={path}: not the hosts of a running command "
                             f"({type(exc).__name__}: {exc})") from exc
        net.attached = True
        return net

    def up(self) -> Hosts:
        """Build the namespaces and the LAN; on any failure remove what was made."""
        if self.attached:
            return self
        check_possible()
        try:
            self._up()
        except BaseException:
            self.down()
            raise
        return self

    def _up(self) -> None:
        used = _used_subnets()
        n = next((k for k in [os.getpid() % 250 + 1, *range(1, 255)] if k not in used), 0)
        if not n:
            raise HostsError(f"option.hosts netns: every {SUBNET_PREFIX}.N.0/24 is in use here")
        self.subnet = f"{SUBNET_PREFIX}.{n}.0/24"
        for name in ("switch", "plant", "controller"):
            self._keeper(name)
        self._ip("switch", "link", "add", "br0", "type", "bridge")
        self._ip("switch", "link", "set", "br0", "up")
        for k, name in enumerate(HOST_NAMES, start=1):
            address = f"{SUBNET_PREFIX}.{n}.{k}"
            if name == "rig":
                iface, pid = self.tag, 0
                self._ip("switch", "link", "add", name, "type", "veth", "peer", "name", iface,
                         "netns", str(os.getpid()))
                with open(f"/proc/sys/net/ipv6/conf/{iface}/disable_ipv6", "w") as f:
                    f.write("1")
            else:
                iface, pid = "eth0", self._keepers[name].pid
                self._ip("switch", "link", "add", name, "type", "veth", "peer", "name", iface,
                         "netns", str(pid))
            self._ip("switch", "link", "set", name, "master", "br0", "up")
            self._ip(name, "addr", "add", f"{address}/24", "dev", iface)
            self._ip(name, "link", "set", iface, "up")
            self.hosts[name] = Host(name, address, iface, pid, _ns_inode(pid))

    def down(self) -> None:
        """Remove the namespaces (their keepers go) and wait until the links are gone."""
        if self.attached:
            return  # the process that made them removes them
        for p in self._keepers.values():
            if p.poll() is None and p.stdin is not None:
                p.stdin.close()  # the keeper's cat ends: so does the namespace
        deadline = time.monotonic() + GONE_WAIT
        for p in self._keepers.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()  # by its PID: it is ours
                p.wait()
            for f in (p.stdout, p.stderr):
                if f is not None:
                    f.close()
        self._keepers.clear()
        link = Path("/sys/class/net") / self.tag
        while link.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        if link.exists():  # a process still in a namespace holds it: the run says so
            raise HostsError(f"option.hosts netns: the link {self.tag} is still here after "
                             f"{GONE_WAIT:g} s (a process is left in a namespace)")

    def __enter__(self) -> Hosts:
        return self.up()

    def __exit__(self, *_exc: object) -> None:
        self.down()

    # -- the run's use of them ------------------------------------------------------
    def address(self, host: str) -> str:
        """``host``'s address on the LAN."""
        return self.hosts[host].address

    def enter(self, host: str) -> None:
        """Move the calling *thread* into ``host``'s namespace (its sockets are then
        that host's); the rest of the process stays where it is."""
        h = self.hosts[host]
        if not h.pid:
            return
        fd = os.open(h.netns, os.O_RDONLY)
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.setns(fd, CLONE_NEWNET) != 0:
                raise HostsError(f"option.hosts netns: cannot enter the {host} host's namespace: "
                                 f"{os.strerror(ctypes.get_errno())}")
        finally:
            os.close(fd)

    def make_vcan(self, name: str = "vcan0") -> bool:
        """Make and raise a vcan on the controller's host (its CAN bus); False where this
        kernel has no vcan (the rig's loopback CAN hub is then run there instead). One
        made already (an earlier variant's run on the same hosts) is used again."""
        shown = self.command("controller", ["ip", "link", "show", "dev", name])
        if subprocess.run(shown, capture_output=True, check=False).returncode == 0:
            self._ip("controller", "link", "set", name, "up")
            return True
        argv = self.command("controller", ["ip", "link", "add", name, "type", "vcan"])
        if subprocess.run(argv, capture_output=True, check=False).returncode != 0:
            return False
        self._ip("controller", "link", "set", name, "up")
        self.vcan = True
        return True

    def netem(self, host: str, spec: Netem) -> None:
        """Put the kernel's netem on ``host``'s link, both ways: on its own interface (what
        it sends) and on its port of the switch (what it is sent)."""
        for where, dev in ((host, self.hosts[host].interface), ("switch", host)):
            argv = self.command(where, ["tc", "qdisc", "add", "dev", dev, "root",
                                        *spec.tc_args()])
            r = subprocess.run(argv, capture_output=True, text=True, check=False)
            if r.returncode != 0:
                why = (r.stderr or r.stdout).strip()
                if "unknown" in why.lower():
                    why += (" -- this kernel has no netem (sch_netem); the microVM tier's "
                            "kernel has (docs/hosts.md)")
                raise HostsError(f"option.netem {host}: `{' '.join(argv)}` failed: {why}")
        self.netems[host] = spec

    def topology(self) -> dict[str, Any]:
        """What the log's metadata says of the network (``hosts``)."""
        return {"kind": "netns", "subnet": self.subnet, "router_host": self.router_on,
                "nodes": dict(NODE_HOST), "recorder_host": self.here,
                "can_host": "controller",
                "netem": {h: {**n.__dict__, "tc": " ".join(n.tc_args())}
                          for h, n in self.netems.items()},
                "hosts": {n: {"address": h.address, "interface": h.interface,
                              "netns": f"net:[{h.netns_inode}]"} for n, h in self.hosts.items()}}

    def describe(self) -> str:
        """One line of the run's output."""
        return f"hosts on the LAN {self.subnet}: " + ", ".join(
            f"{n} {h.address} (net:[{h.netns_inode}])" for n, h in self.hosts.items()) \
            + f"; router on {self.router_on}; recorder on {self.here}" + "".join(
                f"; netem on {h}'s link: {' '.join(n.tc_args())}" for h, n in self.netems.items())


def _die_with_parent() -> None:
    """In the child, before it runs: SIGTERM when the parent dies (prctl(2))."""
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def run_on_host(here: str, argv: list[str], *, router_host: str = "rig",
                netem: dict[str, Netem] | None = None) -> int:
    """Run the command ``forcerig ARGV`` on host ``here`` (``--recorder-host``): make the
    hosts, run the command there (it attaches to them: ``ATTACH_ENV``), remove them.

    The recorder is in the orchestrator's process, and Zenoh's threads keep the network
    namespace of the process they started in, so the orchestrator itself moves: it is
    run again, with the same arguments, inside ``here``'s namespace. This process only
    holds the hosts. A Ctrl-C at the terminal reaches the command (one process group),
    which stops in order; a SIGTERM here is passed on; if this process is killed the
    command gets SIGTERM (parent-death signal) and the namespaces go once it has.
    Returns the command's exit code.
    """
    if here not in HOST_NAMES:
        raise ConfigError(f"option.recorder_host {here!r}: allowed: {', '.join(HOST_NAMES)}")
    net = Hosts(router_host).up()
    proc: subprocess.Popen[bytes] | None = None
    path = ""
    signalled: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        signalled.append(signum)
        if signum == signal.SIGTERM and proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for host, spec in (netem or {}).items():
            net.netem(host, spec)
        with tempfile.NamedTemporaryFile("w", suffix=".json", prefix="forcerig-hosts-",
                                         delete=False) as f:
            json.dump(net.spec(here), f)
            path = f.name
        proc = subprocess.Popen(
            net.command(here, [sys.executable, "-m", "forcerig.rig.cli", *argv]),
            env=dict(os.environ, **{ATTACH_ENV: path}), preexec_fn=_die_with_parent)
        code = proc.wait()
        return 128 - code if code < 0 else code
    finally:
        if proc is not None and proc.poll() is None:
            proc.terminate()  # ours, by its PID
            try:
                proc.wait(GONE_WAIT)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if path:
            Path(path).unlink(missing_ok=True)
        net.down()
