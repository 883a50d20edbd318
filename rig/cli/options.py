"""What the subcommands share: argument types, the scenario's options and their loading,
the Zenoh/hosts set-up of ``run`` and ``demo``, the cluster options, how ``topics`` and
``echo`` find a rig. The flags are read here and nowhere below the CLI."""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from forcerig.errors import RigError
from forcerig.rig import scenario as scen_mod

if TYPE_CHECKING:
    from forcerig.rig.launch.setup import Setup

#: how the code below the command line names a setting in what it says: ``option.NAME``
#: (``option.allow_remote``), which the command line says as its flag (``--allow-remote``)
OPTION = re.compile(r"\boption\.([a-z][a-z_]*)")


def flags_named(text: str, flags: Collection[str] | None = None) -> str:
    """``text`` with each ``option.NAME`` that is one of ``flags`` (``--name-like-this``;
    None: any) said as that flag; other names are left as they are."""
    def flag(m: re.Match[str]) -> str:
        f = "--" + m.group(1).replace("_", "-")
        return f if flags is None or f in flags else m.group(0)

    return OPTION.sub(flag, text)


def parser_flags(parser: argparse.ArgumentParser) -> set[str]:
    """Every ``--flag`` of ``parser`` and its subcommands."""
    out: set[str] = set()
    for action in parser._actions:
        out.update(o for o in action.option_strings if o.startswith("--"))
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= parser_flags(sub)
    return out


def overrides(pairs: list[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in pairs or []:
        if "=" not in item:
            raise RigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = scen_mod.parse_value(v.strip())
    return out


def link_overrides(items: list[str] | None) -> dict[str, Any]:
    """``--link command.delay=2ms`` as scenario overrides ``link.command.delay = 0.002``."""
    from forcerig.bus.links.impair import parse_link_arg

    out: dict[str, Any] = {}
    for item in items or []:
        link, values = parse_link_arg(item)  # refuses bad links, fields, values
        for name, value in values.items():
            out[f"link.{link}.{name}"] = value
    return out


def load(args: argparse.Namespace) -> scen_mod.Scenario:
    over = overrides(args.set)
    over.update(link_overrides(getattr(args, "link", None)))
    if getattr(args, "clock", None):
        over["run.clock"] = args.clock
    return scen_mod.load(args.scenario, over)


def port(text: str) -> int:
    """``--port``: a TCP port, 0 (a free one) to 65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a port number 0..65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {port}")
    return port


def can_spec(text: str) -> str:
    """``--can``: a CAN bus spec of a known form (whether it exists is checked at start)."""
    from forcerig.bus.can.canbus import resolve_can_spec

    if text in ("auto", "loopback"):
        return text
    try:
        resolve_can_spec(text, None)
    except RigError as exc:
        raise argparse.ArgumentTypeError(flags_named(str(exc))) from None
    return text


def log_file(text: str) -> str:
    """``--out`` of ``run``: the log's file name (its folder is made if missing)."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory; give the log's file name, "
                                         "e.g. runs/mine.mcap")
    if p.parent.exists() and not p.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{p.parent} is a file, not a directory")
    return text


def prefix(text: str) -> str:
    """``--prefix``: one Zenoh key chunk (bus.wire.schema.check_prefix)."""
    from forcerig.bus.wire.schema import check_prefix

    try:
        return check_prefix(text)
    except RigError as exc:
        raise argparse.ArgumentTypeError(flags_named(str(exc))) from None


def listen(text: str) -> str:
    """``--listen``: ``tcp/HOST:PORT`` with a port of its own (the rig must know where)."""
    from forcerig.bus.wire.session import endpoint_host_port

    try:
        _, port = endpoint_host_port(text, "--listen")
    except RigError as exc:
        raise argparse.ArgumentTypeError(flags_named(str(exc))) from None
    if port == 0:
        raise argparse.ArgumentTypeError(f"--listen {text}: give the port (0 would be a "
                                         "random one nobody could be told)")
    return text


def run_setup(args: argparse.Namespace) -> Setup:
    """The set-up of ``run`` and ``demo`` (``rig.launch.setup.Setup``): ``--router``
    (loopback unless ``--allow-remote``), ``--listen``, ``--prefix``, ``--port``, ``--can``,
    ``--external``, ``--hosts`` and what goes with it."""
    from forcerig.bus.wire.session import check_endpoint
    from forcerig.rig.launch.setup import Setup

    router = ""
    if args.router:
        router = check_endpoint(args.router, allow_remote=args.allow_remote, flag="--router")
    netem: dict[str, Any] = {}
    attach = ""
    if args.hosts:
        from forcerig.rig.launch.hosts import ATTACH_ENV, check_possible, parse_netem_arg

        check_possible()  # root, ip, nsenter: refused before anything starts
        for item in args.netem or []:
            netem = parse_netem_arg(item, netem)
        attach = os.environ.get(ATTACH_ENV, "")
        if attach:
            netem = {}  # on the links already, put there by the process that made them
    elif args.router_host != "rig" or args.netem or args.recorder_host != "rig":
        flag = (f"--router-host {args.router_host}" if args.router_host != "rig" else
                f"--recorder-host {args.recorder_host}" if args.recorder_host != "rig"
                else "--netem")
        raise RigError(f"{flag}: only with --hosts netns")
    return Setup(router=router, listen=tuple(args.listen or ()), prefix=args.prefix,
                 port=args.port, can=args.can, external=tuple(getattr(args, "external", None)
                                                              or ()),
                 hosts=args.hosts or "", router_host=args.router_host, netem=netem,
                 hosts_attach=attach, transport=transport_of(args),
                 probes=getattr(args, "transport", None) or "inproc")


def elsewhere(args: argparse.Namespace, setup: Setup) -> int | None:
    """``--recorder-host plant|controller``: the whole command run again on that host
    (``rig.hosts.run_on_host``), its exit code; None to run here."""
    if not setup.hosts or args.recorder_host == "rig" or setup.hosts_attach:
        return None
    from forcerig.rig.launch.hosts import run_on_host

    if args.foxglove:
        raise RigError(f"--foxglove with --recorder-host {args.recorder_host}: the live "
                       "server would listen on that host's own loopback, out of reach; "
                       "watch the log afterwards, or keep the recorder on the rig host")
    return run_on_host(args.recorder_host, sys.argv[1:], router_host=args.router_host,
                       netem=dict(setup.netem))


@contextlib.contextmanager
def live(args: argparse.Namespace) -> Iterator[Any]:
    """``--foxglove [HOST:PORT]``: Foxglove's live server for the whole command (every
    variant's run on it, one after the other), stopped when the command ends."""
    if not args.foxglove:
        yield None
        return
    from forcerig.rig.recording.liveview import LiveServer, parse_address

    host, port = parse_address(args.foxglove, allow_remote=bool(args.listen))
    server = LiveServer(host, port)
    print(f"[rig] Foxglove live: {server.address} (Foxglove: Open connection -> Foxglove "
          "WebSocket)", file=sys.stderr, flush=True)
    try:
        yield server
    finally:
        server.stop()


def cluster_args(args: argparse.Namespace) -> str:
    """``--cluster`` / ``--scheduler`` of sweep and paper, checked: the scheduler (or "")."""
    if not args.scheduler:
        if args.allow_remote_scheduler:
            raise RigError("--allow-remote-scheduler: only with --scheduler tcp://HOST:PORT")
        return ""
    if args.cluster != "dask":
        raise RigError(f"--scheduler {args.scheduler}: only with --cluster dask "
                       f"(--cluster is {args.cluster})")
    from forcerig.rig.launch.cluster import check_scheduler

    return check_scheduler(args.scheduler, allow_remote=args.allow_remote_scheduler)


def cluster_options(sp: argparse.ArgumentParser, what: str) -> None:
    """The engine options of ``sweep`` and ``paper`` (docs/hosts.md, "on a Dask cluster")."""
    sp.add_argument("--cluster", choices=("local", "dask"), default="local",
                    help=f"where the {what} run: local (default): child processes on this "
                    f"machine, --workers at a time; dask: tasks on a Dask cluster, embedded on "
                    f"this machine (--workers worker processes, loopback only) unless "
                    f"--scheduler")
    sp.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                    help="with --cluster dask: the Dask scheduler of a running cluster (its "
                    "workers need forcerig, and --out on a path they reach)")
    sp.add_argument("--allow-remote-scheduler", action="store_true",
                    help="allow a --scheduler that is not on loopback")


def arm_arg(sp: argparse.ArgumentParser, what: str) -> None:
    """``--arm``: which arm's scenarios the command runs (``rig.scenario.arm_scenarios``)."""
    from forcerig.arm import ARMS

    sp.add_argument("--arm", choices=tuple(ARMS), default="puma560",
                    help=f"the arm whose {what} to run: puma560 (the paper's, scenarios/) or "
                    "panda (the 7-DoF Franka Emika Panda, scenarios/panda/); default puma560")


def transport_arg(sp: argparse.ArgumentParser, default: str, probes: bool = False) -> None:
    """``--transport``: what carries the nodes' messages (``rig.launch.setup.Setup``);
    ``probes``: the command's bisections take it too, and by default inproc."""
    sp.add_argument("--transport", choices=("zenoh", "inproc"), default=None,
                    help="zenoh: a process per node over Zenoh and CAN (the rig); inproc: a "
                    "lockstep run's nodes stepped in one process, the same code, the same "
                    "values bit for bit, without the processes' start-up and hops (default "
                    f"{default}"
                    + ("; a bisection's probes inproc unless --transport zenoh is given"
                       if probes else "") + ")")
    sp.set_defaults(transport_default=default)


def transport_of(args: argparse.Namespace) -> str:
    """The transport a command's runs take: ``--transport``, else the command's default."""
    return getattr(args, "transport", None) or getattr(args, "transport_default", "zenoh")


def zenoh_args(sp: argparse.ArgumentParser) -> None:
    """The set-up options of ``run`` and ``demo``, what ``run_setup`` reads: the CAN bus and
    the Zenoh options (docs/live.md, "Routers, prefixes and live topics")."""
    sp.add_argument("--can", type=can_spec,
                    help="CAN bus: auto | loopback | socketcan:IFACE | virtual:NAME")
    sp.add_argument("--port", type=port, default=0,
                    help="the spawned router's port on 127.0.0.1 (default: a free one)")
    sp.add_argument("--router", metavar="tcp/HOST:PORT",
                    help="use this existing Zenoh router (e.g. zenohd) instead of spawning "
                    "one; on another host only with --allow-remote")
    sp.add_argument("--allow-remote", action="store_true",
                    help="allow a --router that is not on loopback (127.0.0.0/8, ::1)")
    sp.add_argument("--listen", action="append", type=listen, metavar="tcp/HOST:PORT",
                    help="the spawned router also listens here (repeatable), on purpose, e.g. "
                    "tcp/0.0.0.0:7448 for nodes on other hosts; it always listens on "
                    "127.0.0.1 too (--port)")
    sp.add_argument("--prefix", type=prefix, default="forcerig", metavar="NAME",
                    help="the first chunk of every key of this rig (default forcerig): rigs "
                    "on one router with different prefixes do not cross")
    sp.add_argument("--hosts", choices=("netns",),
                    help="spread the rig over network hosts made for the run (root): the "
                    "plant on one, the controller and the sensor with their CAN bus on "
                    "another, joined by veth links on a LAN of their own; removed after the "
                    "run, however it ends (docs/hosts.md)")
    sp.add_argument("--router-host", choices=("rig", "plant", "controller"), default="rig",
                    help="with --hosts netns: the host the router runs on (default rig: this "
                    "machine, with the recorder)")
    sp.add_argument("--recorder-host", choices=("rig", "plant", "controller"), default="rig",
                    help="with --hosts netns: the host the recorder (and so the orchestrator, "
                    "which holds it) runs on (default rig: this machine)")
    sp.add_argument("--netem", action="append", metavar="HOST.FIELD=VALUE",
                    help="with --hosts netns: the kernel's netem on HOST's link, both ways "
                    "(repeatable): plant.delay=20ms, plant.jitter=2ms:normal, plant.loss=1%% "
                    "(HOST plant or controller; needs a kernel with sch_netem)")
    sp.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                    help="serve the run live to Foxglove (WebSocket) on HOST:PORT (default "
                    "127.0.0.1:8765); not loopback only with --listen")


def rig_args(sp: argparse.ArgumentParser) -> None:
    """How ``topics`` and ``echo`` find a running rig."""
    g = sp.add_argument_group("which rig (default: the one whose state file is in runs/.live)")
    g.add_argument("--port", type=port, help="its router's port on 127.0.0.1")
    g.add_argument("--connect", metavar="tcp/HOST:PORT", help="its router's endpoint")
    g.add_argument("--allow-remote", action="store_true",
                   help="allow a --connect that is not on loopback")
    g.add_argument("--prefix", type=prefix, metavar="NAME",
                   help="its key prefix (default: from its state file, else forcerig)")
    g.add_argument("--pid", type=int, help="the rig whose orchestrator has this PID")
    g.add_argument("--live-dir", default="runs/.live", metavar="DIR",
                   help="where the running rigs' state files are (default runs/.live, "
                   "relative to where they were started)")


def live_rig(args: argparse.Namespace) -> tuple[str, str, Any]:
    """The rig ``topics`` and ``echo`` look at: endpoint, prefix, its state file or None."""
    from forcerig.rig.recording.watch import find_rig

    return find_rig(port=args.port, connect=args.connect, prefix=args.prefix, pid=args.pid,
                    allow_remote=args.allow_remote, directory=Path(args.live_dir))


def scenario_args(sp: argparse.ArgumentParser, default: str | None = None) -> None:
    if default is not None:
        sp.add_argument("scenario", nargs="?", default=default,
                        help="scenario name or path to a .toml file"
                        + (f" (default {default})" if default else ""))
    else:
        sp.add_argument("scenario", help="scenario name (e.g. III-1) or path to a .toml file")
    sp.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                    help="override a scenario key (repeatable), e.g. controller.kp_scale=2")
    sp.add_argument("--clock", choices=("lockstep", "realtime"),
                    help="lockstep: deterministic; realtime: plant paced at 1/dt")
    sp.add_argument("--link", action="append", metavar="LINK.FIELD=VALUE",
                    help="impair a link (repeatable): LINK is state, truth, can or "
                    "command; FIELD delay, jitter (VALUE[:uniform|normal|pareto]), loss, "
                    "burst (ge_p:ge_r), reorder, reorder_gap, duplicate; e.g. "
                    "command.delay=2ms, command.jitter=0.5ms:normal, can.loss=1%%")
    sp.add_argument("--json", action="store_true", help="machine-readable output")
