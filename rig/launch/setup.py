"""How a run's processes meet: the Zenoh router, the key prefix, the CAN bus and the hosts.

One frozen value, checked once when it is made, handed from the command line to every run
of a command (each variant, each bisection probe) and to the orchestrator that starts it.
Its errors name its fields as ``option.FIELD``, as every error below the command line names
a setting; the command line says its own flag for each (``rig.cli.options.flags_named``),
so nothing below it knows a flag's name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from forcerig.bus.wire import schema
from forcerig.errors import ConfigError
from forcerig.rig.launch.hosts import Netem, check_router_host

#: the nodes a run may leave to be started elsewhere (``Setup.external``)
NODES = ("plant", "sensor", "controller")
#: what may carry a run's messages (``Setup.transport``)
TRANSPORTS = ("zenoh", "inproc")


@dataclass(frozen=True)
class Setup:
    """The Zenoh/CAN set-up of a run; the defaults: everything on this machine's loopback,
    a router of the run's own on a free port, the CAN bus chosen by the scenario."""

    #: an existing Zenoh router's endpoint to use instead of spawning one ("": spawn one;
    #: checked by whoever took it from the user: loopback unless allowed)
    router: str = ""
    #: more endpoints the spawned router listens on, on purpose (nodes on other hosts)
    listen: tuple[str, ...] = ()
    #: the spawned router's port on 127.0.0.1 (0: a free one)
    port: int = 0
    #: the head of every key of this rig, so that rigs sharing a router do not cross
    prefix: str = schema.PREFIX
    #: the CAN bus: None (the scenario's ``link.can_bus``), auto, loopback,
    #: socketcan:IFACE, virtual:NAME
    can: str | None = None
    #: the nodes not spawned: the run waits for them, started elsewhere
    external: tuple[str, ...] = ()
    #: "" (every process on this machine's loopback) or "netns" (``rig.launch.hosts``)
    hosts: str = ""
    #: with hosts: the host the router runs on
    router_host: str = "rig"
    #: with hosts: the kernel's netem on the links of the hosts it names
    netem: Mapping[str, Netem] = field(default_factory=dict)
    #: the hosts were made by the process that started this one on one of them
    #: (``rig.launch.hosts.run_on_host``): this run uses them as they are
    hosts_attach: str = ""
    #: what carries the nodes' messages: ``zenoh`` (the rig: a process per node) or
    #: ``inproc`` (lockstep only: the nodes stepped in one process, ``rig.launch.inproc``)
    transport: str = "zenoh"
    #: what carries a bisection's probes: by default ``inproc`` (each probe is a lockstep
    #: run, and inproc records what the rig records, bit for bit), whatever the row's own
    #: runs take; ``zenoh`` runs them on the rig with this set-up
    probes: str = "inproc"

    def __post_init__(self) -> None:
        """Refuse what cannot go together, before anything starts."""
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "external", tuple(self.external))
        object.__setattr__(self, "netem", MappingProxyType(dict(self.netem)))
        object.__setattr__(self, "prefix", schema.check_prefix(self.prefix))
        if self.router and (self.port or self.listen):
            raise ConfigError(f"option.router {self.router}: the rig spawns no router of its "
                              "own, so option.port and option.listen (which are its router's) "
                              "do not apply")
        if bad := [n for n in self.external if n not in NODES]:
            raise ConfigError(f"option.external {bad[0]!r}: allowed: {', '.join(NODES)}")
        if self.hosts not in ("", "netns"):
            raise ConfigError(f"option.hosts {self.hosts!r}: allowed: netns (or none: "
                              "loopback)")
        if self.hosts and (self.router or self.listen or self.external):
            other = ("option.router" if self.router else "option.listen" if self.listen
                     else "option.external")
            raise ConfigError(f"option.hosts netns makes the run's own network, so {other} "
                              "(which joins hosts of your own) does not apply; see "
                              "docs/hosts.md's two-machine recipe for that")
        for name, value in (("transport", self.transport), ("probes", self.probes)):
            if value not in TRANSPORTS:
                raise ConfigError(f"option.{name} {value!r}: allowed: {', '.join(TRANSPORTS)}")
        if self.transport == "inproc":
            given = [name for name, on in (
                ("option.router", self.router), ("option.listen", self.listen),
                ("option.port", self.port), ("option.can", self.can),
                ("option.external", self.external), ("option.hosts", self.hosts))
                if on]
            if given:
                raise ConfigError(f"{given[0]}: the inproc transport steps the three nodes "
                                  "in one process, with no router, no network and no CAN "
                                  "bus of the machine's: only with option.transport zenoh")
        check_router_host(self.router_host)
        if self.netem and not self.hosts:
            raise ConfigError("option.netem: the kernel's netem goes on the links between "
                              "hosts: only with option.hosts netns (on one host: the "
                              "scenario's link impairments)")

    def replace(self, **changes: Any) -> Setup:
        """A copy with ``changes`` (checked again)."""
        return dataclasses.replace(self, **changes)


def probe_setup(setup: Setup | None, clock: str = "lockstep") -> Setup:
    """The set-up of a bisection's probes on ``clock``: ``setup`` itself when they run on
    the rig (``probes = "zenoh"``, or a realtime bisection: realtime is the rig's), else
    the inproc transport under the same key prefix."""
    setup = setup or Setup()
    if setup.probes == "zenoh" or clock != "lockstep":
        return setup
    return Setup(prefix=setup.prefix, transport="inproc", probes="inproc")
