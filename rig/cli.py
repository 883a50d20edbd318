"""The ``forcerig`` command: run experiments, predict, analyse, run single nodes.

Argument parsing lives only here; every command calls a ``main``-style function with
a validated configuration.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from forcerig import __version__
from forcerig.errors import RigError
from forcerig.rig import scenario as scen_mod

EXAMPLES = """
examples:
  forcerig demo                            # the headline: direct vs integral force feedback
  forcerig demo --clock lockstep --link command.delay=1ms   # the same, deterministic
  forcerig run III-1                       # one experiment, lockstep, log in runs/III-1.mcap
  forcerig run III-2 --clock realtime      # the same at 1 kHz on the wall clock
  forcerig run III-3 --set controller.kp_scale=3 --out /tmp/x.mcap
  forcerig run sweep-integral --link command.delay=2ms --link command.jitter=0.5ms:normal
  forcerig predict III-1                   # what the theory says
  forcerig sweep sweep-direct --vary controller.k_f=0.25:2:8 --vary link.command.delay=0:5ms:6
  forcerig analyse runs/III-1.mcap --json  # what the log says
  forcerig node plant --connect tcp/127.0.0.1:7447 --config-json cfg.json
  forcerig run III-1 --prefix rig-a --router tcp/127.0.0.1:7447  # share a router
  forcerig topics                          # a running rig's keys, rates, types
  forcerig echo plant/state --count 3      # its messages as JSON lines
  forcerig schema --out /tmp/contract      # the wire contract, to write a node of your own
  forcerig run III-1 --external controller # ... and run the rig with it in the controller's place
"""


def _overrides(pairs: list[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in pairs or []:
        if "=" not in item:
            raise RigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = scen_mod.parse_value(v.strip())
    return out


def _link_overrides(items: list[str] | None) -> dict[str, Any]:
    """``--link command.delay=2ms`` as scenario overrides ``link.command.delay = 0.002``."""
    from forcerig.bus.impair import parse_link_arg

    out: dict[str, Any] = {}
    for item in items or []:
        link, values = parse_link_arg(item)  # refuses bad links, fields, values
        for name, value in values.items():
            out[f"link.{link}.{name}"] = value
    return out


def _load(args: argparse.Namespace) -> scen_mod.Scenario:
    over = _overrides(args.set)
    over.update(_link_overrides(getattr(args, "link", None)))
    if getattr(args, "clock", None):
        over["run.clock"] = args.clock
    return scen_mod.load(args.scenario, over)


def _port(text: str) -> int:
    """``--port``: a TCP port, 0 (a free one) to 65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a port number 0..65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {port}")
    return port


def _can(text: str) -> str:
    """``--can``: a CAN bus spec of a known form (whether it exists is checked at start)."""
    from forcerig.bus.canbus import resolve_can_spec

    if text in ("auto", "loopback"):
        return text
    try:
        resolve_can_spec(text, None)
    except RigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _log_file(text: str) -> str:
    """``--out`` of ``run``: the log's file name (its folder is made if missing)."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory; give the log's file name, "
                                         "e.g. runs/mine.mcap")
    if p.parent.exists() and not p.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{p.parent} is a file, not a directory")
    return text


def _prefix(text: str) -> str:
    """``--prefix``: one Zenoh key chunk (bus.schema.check_prefix)."""
    from forcerig.bus.schema import check_prefix

    try:
        return check_prefix(text)
    except RigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _listen(text: str) -> str:
    """``--listen``: ``tcp/HOST:PORT`` with a port of its own (the rig must know where)."""
    from forcerig.bus.session import endpoint_host_port

    try:
        _, port = endpoint_host_port(text, "--listen")
    except RigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if port == 0:
        raise argparse.ArgumentTypeError(f"--listen {text}: give the port (0 would be a "
                                         "random one nobody could be told)")
    return text


def _zenoh_setup(args: argparse.Namespace) -> dict[str, Any]:
    """The Zenoh set-up of ``run`` and ``demo``: ``--router`` (loopback unless
    ``--allow-remote``), ``--listen``, ``--prefix``, ``--port``."""
    from forcerig.bus.session import check_endpoint

    router = ""
    if args.router:
        router = check_endpoint(args.router, allow_remote=args.allow_remote, flag="--router")
        if args.port or args.listen:
            raise RigError(f"--router {router}: the rig then spawns no router of its own, so "
                           f"{'--port' if args.port else '--listen'} (its router's) cannot apply")
    netem: dict[str, Any] = {}
    attach = ""
    if args.hosts:
        from forcerig.rig.hosts import ATTACH_ENV, check_possible, parse_netem_arg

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
    return {"router": router, "listen": tuple(args.listen or ()), "prefix": args.prefix,
            "port": args.port, "hosts": args.hosts or "", "router_host": args.router_host,
            "netem": netem, "hosts_attach": attach}


def _elsewhere(args: argparse.Namespace, setup: dict[str, Any]) -> int | None:
    """``--recorder-host plant|controller``: the whole command run again on that host
    (``rig.hosts.run_on_host``), its exit code; None to run here."""
    if not setup["hosts"] or args.recorder_host == "rig" or setup["hosts_attach"]:
        return None
    from forcerig.rig.hosts import run_on_host

    if args.foxglove:
        raise RigError(f"--foxglove with --recorder-host {args.recorder_host}: the live "
                       "server would listen on that host's own loopback, out of reach; "
                       "watch the log afterwards, or keep the recorder on the rig host")
    return run_on_host(args.recorder_host, sys.argv[1:], router_host=args.router_host,
                       netem=setup["netem"])


@contextlib.contextmanager
def _live(args: argparse.Namespace) -> Iterator[Any]:
    """``--foxglove [HOST:PORT]``: Foxglove's live server for the whole command (every
    variant's run on it, one after the other), stopped when the command ends."""
    if not args.foxglove:
        yield None
        return
    from forcerig.rig.liveview import LiveServer, parse_address

    host, port = parse_address(args.foxglove, allow_remote=bool(args.listen))
    server = LiveServer(host, port)
    print(f"[rig] Foxglove live: {server.address} (Foxglove: Open connection -> Foxglove "
          "WebSocket)", file=sys.stderr, flush=True)
    try:
        yield server
    finally:
        server.stop()


def cmd_run(args: argparse.Namespace) -> int:
    """forcerig run: every variant of the scenario, then the verdict of its claim."""
    from forcerig.rig.experiment import run_scenario

    scen = _load(args)
    out = Path(args.out) if args.out else Path("runs") / f"{scen.run.id}.mcap"
    setup = _zenoh_setup(args)
    if (code := _elsewhere(args, setup)) is not None:
        return code
    with _live(args) as live:
        report = run_scenario(scen, out, can=args.can, external=tuple(args.external or ()),
                              progress=not args.no_progress, live=live, **setup)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(report.text())
    return 0 if report.ok else 1


def cmd_demo(args: argparse.Namespace) -> int:
    """forcerig demo: direct vs integral force feedback with real transport latency."""
    from forcerig.rig.demo import run_demo, table

    scen = _load(args)
    t0 = time.monotonic()
    setup = _zenoh_setup(args)
    if (code := _elsewhere(args, setup)) is not None:
        return code
    with _live(args) as live:
        rows, fig, report = run_demo(scen, Path(args.out), can=args.can,
                                     progress=not args.no_progress, live=live, **setup)
    failed = [f"{n}: {r.failure}" for n, r in report.runs.items() if not r.ok]
    if args.json:
        print(json.dumps({"rows": [r.to_dict() for r in rows], "plot": str(fig),
                          "failed": failed}, indent=2))
    else:
        print(f"\n{scen.run.title} ({scen.run.clock}, {time.monotonic() - t0:.0f} s)")
        print(f"  claim: {scen.run.claim}\n")
        print(table(rows))
        for f in failed:
            print(f"RUN FAILED: {f}")
        print(f"\nplot: {fig}\nlogs: {args.out}/")
        late = [r for r in rows if not r.timing_ok]
        ok = rows and all(r.ok for r in rows) and not failed and not late
        if late:
            print("verdict: TIMING NOT MET in " + ", ".join(r.variant for r in late)
                  + ": those runs measured this machine's timing, not the law (see above); "
                  "the claims were neither reproduced nor refuted")
        else:
            print("verdict: the paper's claims " + ("REPRODUCED" if ok else "NOT REPRODUCED"))
        if not ok and not late:
            print("  (a run that disagrees is a finding: see its log with forcerig analyse)")
    return 0 if rows and all(r.ok and r.timing_ok for r in rows) and not failed else 1


def _cluster_args(args: argparse.Namespace) -> str:
    """``--cluster`` / ``--scheduler`` of sweep and paper, checked: the scheduler (or "")."""
    if not args.scheduler:
        if args.allow_remote_scheduler:
            raise RigError("--allow-remote-scheduler: only with --scheduler tcp://HOST:PORT")
        return ""
    if args.cluster != "dask":
        raise RigError(f"--scheduler {args.scheduler}: only with --cluster dask "
                       f"(--cluster is {args.cluster})")
    from forcerig.rig.cluster import check_scheduler

    return check_scheduler(args.scheduler, allow_remote=args.allow_remote_scheduler)


def _cluster_options(sp: argparse.ArgumentParser, what: str) -> None:
    """The engine options of ``sweep`` and ``paper`` (README, "On a Dask cluster")."""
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


def cmd_sweep(args: argparse.Namespace) -> int:
    """forcerig sweep: a grid of lockstep runs, a stability map, a CSV."""
    from forcerig.rig.sweep import (
        parse_vary,
        plot_map,
        read_json,
        run_sweep,
        summary,
        write_csv,
        write_json,
    )

    if args.replot:
        sw = read_json(Path(args.replot) / "sweep.json")
        print(summary(sw))
        print(f"map: {plot_map(sw, Path(args.replot) / 'map.png')}")
        return 0
    if not args.scenario:
        raise RigError("forcerig sweep: give a SCENARIO (or --replot DIR)")
    scen = _load(args)
    if args.variant:
        scen = scen_mod.variant(scen, args.variant)
    elif scen.variants:
        raise RigError(f"{scen.run.id} has variants ({', '.join(scen.variants)}): "
                       "choose one with --variant")
    if not 1 <= len(args.vary or []) <= 2:
        raise RigError("give one or two --vary KEY=LO:HI:N (the map's axes)")
    axes = [parse_vary(v, scen) for v in args.vary]
    scheduler = _cluster_args(args)
    out = Path(args.out or f"runs/sweep-{scen.run.id}")
    sw = run_sweep(scen, axes, out, workers=args.workers, progress=not args.no_progress,
                   cluster=args.cluster, scheduler=scheduler,
                   allow_remote=args.allow_remote_scheduler)
    csv_path = write_csv(sw, out / "sweep.csv")
    write_json(sw, out / "sweep.json")
    png = plot_map(sw, out / "map.png")
    if args.json:
        print(json.dumps({"points": sw.points, "accuracy": sw.accuracy(), "csv": str(csv_path),
                          "map": str(png), "wall_s": sw.wall_s}, indent=2, default=str))
    else:
        print(summary(sw))
        print(f"map: {png}\ncsv: {csv_path}")
    return 0 if sw.accuracy()["failed_runs"] == 0 else 1


def _show(v: Any) -> str:
    """A prediction's value, rounded for reading."""
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    return str(v)


def cmd_predict(args: argparse.Namespace) -> int:
    """forcerig predict: the theory's predictions for each variant."""
    from forcerig.rig.experiment import predict_scenario

    scen = _load(args)
    preds = predict_scenario(scen)
    if args.json:
        print(json.dumps(preds, indent=2))
    else:
        print(f"{scen.run.id}: {scen.run.title}\n  claim: {scen.run.claim}")
        for name, p in preds.items():
            print(f"-- {name}:")
            for k, v in p.items():
                print(f"   {k:34s} {_show(v)}")
    return 0


def cmd_analyse(args: argparse.Namespace) -> int:
    """forcerig analyse: figures from one MCAP log."""
    from forcerig.rig.analysis import format_analysis, read_log
    from forcerig.rig.verdict import analyse_log

    log = read_log(Path(args.mcap))
    if "scenario" not in log.metadata.get("forcerig", {}):
        raise RigError(f"{args.mcap}: no run's scenario in it ({log.read} messages read"
                       + (f"; {log.damage}" if log.damage else "") + "): not a forcerig log, "
                       "or one cut before its first metadata record")
    if log.damage:
        print(f"[analyse] {args.mcap}: {log.damage}; analysing the {log.read} messages "
              "read (forcerig recover LOG writes a finished copy)", file=sys.stderr)
    res = analyse_log(log)
    if not args.no_plot:
        from forcerig.rig.plot import plot_latency

        png = Path(args.plot) if args.plot else Path(args.mcap).with_suffix(".latency.png")
        res["latency_plot"] = str(plot_latency(log, png))
    print(json.dumps(res, indent=2) if args.json else format_analysis(res))
    if not args.json and res.get("latency_plot"):
        print(f"  latency plot: {res['latency_plot']}")
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    """forcerig recover: a finished copy of an unfinished or damaged log."""
    from forcerig.rig.analysis import recover

    src = Path(args.mcap)
    if not src.is_file():
        raise RigError(f"no such log: {src}")
    out = Path(args.out) if args.out else src.with_name(f"{src.stem}.recovered{src.suffix}")
    if out.resolve() == src.resolve():
        raise RigError(f"--out {out}: that is the log itself; give another file")
    n, damage = recover(src, out)
    print(f"{src}: {damage or 'a finished log, nothing to recover'}; wrote {n} messages to "
          f"{out}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """forcerig replay: run a log's scenario again and compare the recorded values."""
    from forcerig.rig.replay import replay

    src = Path(args.mcap)
    out = Path(args.out) if args.out else src.with_name(f"{src.stem}.replay{src.suffix}")
    r = replay(src, out, progress=not args.no_progress)
    if args.json:
        print(json.dumps(r.to_dict(), indent=2))
    elif not r.ok:
        print(f"replay of {src} FAILED: {r.failure}")
    elif r.identical is None:
        print(f"replayed {src} into {out}; not compared: {r.first_difference}")
    else:
        print(f"replayed {src} into {out}: " + ("identical, bit for bit" if r.identical
                                                else f"DIFFERS: {r.first_difference}"))
    return 0 if r.ok and r.identical is not False else 1


def cmd_vcan(args: argparse.Namespace) -> int:
    """forcerig vcan up|down|status: virtual SocketCAN interfaces."""
    from forcerig.bus import vcan

    names = vcan.interface_names(args.name, args.count)
    if args.action == "status":
        ok, lines = vcan.status(names)
        print("\n".join(lines))
        return 0 if ok else 1
    done = vcan.up(names) if args.action == "up" else vcan.down(names)
    print("\n".join(done))
    return 0


def cmd_node(args: argparse.Namespace) -> int:
    """forcerig node: one process of the rig (the orchestrator spawns these)."""
    from forcerig.bus.session import check_endpoint

    check_endpoint(args.connect, allow_remote=args.allow_remote)
    if args.config_json:
        scen = scen_mod.from_json(Path(args.config_json).read_text())
    elif args.scenario:
        scen = scen_mod.load(args.scenario, _overrides(args.set))
    else:
        raise RigError("forcerig node: give --config-json FILE or --scenario NAME")
    if args.name == "plant":
        from forcerig.plant.node import main as plant_main

        return plant_main(scen, args.connect, args.prefix)
    if args.name == "sensor":
        from forcerig.sensor.node import main as sensor_main

        return sensor_main(scen, args.connect, args.can, args.prefix)
    from forcerig.controller.node import main as controller_main

    return controller_main(scen, args.connect, args.can, args.prefix)


def _live_rig(args: argparse.Namespace) -> tuple[str, str, Any]:
    """The rig ``topics`` and ``echo`` look at: endpoint, prefix, its state file or None."""
    from forcerig.rig.watch import find_rig

    return find_rig(port=args.port, connect=args.connect, prefix=args.prefix, pid=args.pid,
                    allow_remote=args.allow_remote, directory=Path(args.live_dir))


def cmd_topics(args: argparse.Namespace) -> int:
    """forcerig topics: the keys of a running rig, their rates, types and encodings."""
    from forcerig.rig.watch import connect_reader, format_topics, topics_json, watch_topics

    if not 0 < args.seconds <= 3600:
        raise RigError(f"--seconds {args.seconds:g}: allowed: more than 0, at most 3600")
    endpoint, prefix, rig = _live_rig(args)
    session = connect_reader(endpoint)
    try:
        seen, alive = watch_topics(session, prefix, args.seconds)
    except KeyboardInterrupt:
        return 130
    finally:
        session.close()
    if args.json:
        print(json.dumps(topics_json(seen, alive, prefix, args.seconds, rig, endpoint),
                         indent=2))
    else:
        print(format_topics(seen, alive, prefix, args.seconds, rig.describe() if rig else
                            f"rig {prefix!r} at {endpoint}"))
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    """forcerig schema: the wire contract, to write a node without this package."""
    from forcerig.rig import contract

    prefix = args.prefix
    if args.out is None:
        doc = contract.contract(prefix)
        print(json.dumps(doc, indent=2) if args.json else contract.readme(doc), end="")
        return 0
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise RigError(f"--out {out}: not a folder")
    written = contract.export(out, prefix)
    print(f"wrote the wire contract ({len(written)} files) to {out}/: keys.json, README.md, "
          "ft_sensor.dbc, schema/*.json", file=sys.stderr)
    return 0


def cmd_echo(args: argparse.Namespace) -> int:
    """forcerig echo TOPIC: every message on a topic of a running rig, as JSON lines."""
    from forcerig.rig.watch import connect_reader, echo, topic_key

    if args.count < 0:
        raise RigError(f"--count {args.count}: allowed: 0 (no end) or more")
    if args.timeout < 0:
        raise RigError(f"--timeout {args.timeout:g}: allowed: 0 (none) or more seconds")
    endpoint, prefix, rig = _live_rig(args)
    key = topic_key(prefix, args.topic)  # a bad key expression is refused before connecting
    session = connect_reader(endpoint)
    print(f"[echo] {key} of {rig.describe() if rig else f'the rig at {endpoint}'}",
          file=sys.stderr, flush=True)
    why, got = "", True
    try:
        why, got = echo(session, prefix, args.topic, count=args.count, with_key=args.with_key,
                        timeout=args.timeout)
    except BrokenPipeError:  # | head: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        why = "the output was closed"
    finally:
        session.close()
    print(f"[echo] {key}: {why}", file=sys.stderr)
    return 0 if got or not args.timeout else 1


def cmd_paper(args: argparse.Namespace) -> int:
    """forcerig paper: the whole claims table (or --only rows), table and report."""
    from forcerig.rig.paper import listing, markdown, run_paper, table
    from forcerig.rig.rows import paper_rows

    known = list(paper_rows())
    if args.list:
        print(listing())
        return 0
    rows = args.only or known
    unknown = [r for r in rows if r not in known]
    if unknown:
        raise RigError(f"--only {unknown[0]!r}: not a row; rows: {', '.join(known)}")
    scheduler = _cluster_args(args)
    outdir = Path(args.out)
    t0 = time.monotonic()
    results = run_paper(rows, outdir, workers=args.workers, progress=not args.no_progress,
                        cluster=args.cluster, scheduler=scheduler,
                        allow_remote=args.allow_remote_scheduler)
    print(table(results))
    report = outdir / "report.md"
    report.write_text(markdown(results, outdir))
    bad = [r["id"] for r in results if not r.get("ok")]
    print(f"{len(results) - len(bad)} of {len(results)} rows agree "
          f"({time.monotonic() - t0:.0f} s); report: {report}")
    if bad:
        print(f"rows that disagree or failed: {', '.join(bad)}")
    return 1 if bad else 0


def _zenoh_args(sp: argparse.ArgumentParser) -> None:
    """The Zenoh options of ``run`` and ``demo`` (README, "Routers, prefixes and live
    topics")."""
    sp.add_argument("--port", type=_port, default=0,
                    help="the spawned router's port on 127.0.0.1 (default: a free one)")
    sp.add_argument("--router", metavar="tcp/HOST:PORT",
                    help="use this existing Zenoh router (e.g. zenohd) instead of spawning "
                    "one; on another host only with --allow-remote")
    sp.add_argument("--allow-remote", action="store_true",
                    help="allow a --router that is not on loopback (127.0.0.0/8, ::1)")
    sp.add_argument("--listen", action="append", type=_listen, metavar="tcp/HOST:PORT",
                    help="the spawned router also listens here (repeatable), on purpose, e.g. "
                    "tcp/0.0.0.0:7448 for nodes on other hosts; it always listens on "
                    "127.0.0.1 too (--port)")
    sp.add_argument("--prefix", type=_prefix, default="forcerig", metavar="NAME",
                    help="the first chunk of every key of this rig (default forcerig): rigs "
                    "on one router with different prefixes do not cross")
    sp.add_argument("--hosts", choices=("netns",),
                    help="spread the rig over network hosts made for the run (root): the "
                    "plant on one, the controller and the sensor with their CAN bus on "
                    "another, joined by veth links on a LAN of their own; removed after the "
                    "run, however it ends (README, \"Across hosts\")")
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


def _rig_args(sp: argparse.ArgumentParser) -> None:
    """How ``topics`` and ``echo`` find a running rig."""
    g = sp.add_argument_group("which rig (default: the one whose state file is in runs/.live)")
    g.add_argument("--port", type=_port, help="its router's port on 127.0.0.1")
    g.add_argument("--connect", metavar="tcp/HOST:PORT", help="its router's endpoint")
    g.add_argument("--allow-remote", action="store_true",
                   help="allow a --connect that is not on loopback")
    g.add_argument("--prefix", type=_prefix, metavar="NAME",
                   help="its key prefix (default: from its state file, else forcerig)")
    g.add_argument("--pid", type=int, help="the rig whose orchestrator has this PID")
    g.add_argument("--live-dir", default="runs/.live", metavar="DIR",
                   help="where the running rigs' state files are (default runs/.live, "
                   "relative to where they were started)")


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``forcerig``."""
    p = argparse.ArgumentParser(
        prog="forcerig",
        description="Wen & Murphy (1991) position/force control on a distributed rig: "
        "a DART PUMA 560, a CAN F/T sensor and a controller over Zenoh.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"forcerig {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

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

    r = sub.add_parser("run", help="run an experiment across the three processes",
                       description="Start a Zenoh router on loopback (or use --router's), "
                       "spawn plant, sensor and controller, run every variant of the scenario "
                       "with a progress bar, record everything to MCAP and compare with the "
                       "theory. While it runs, forcerig topics and forcerig echo (from the "
                       "same folder) show its messages.")
    scenario_args(r)
    r.add_argument("--out", type=_log_file,
                   help="MCAP file (default runs/<id>.mcap; variants add .<name>)")
    r.add_argument("--can", type=_can,
                   help="CAN bus: auto | loopback | socketcan:IFACE | virtual:NAME")
    r.add_argument("--external", action="append", choices=("plant", "sensor", "controller"),
                   help="do not spawn this node: wait for one started elsewhere")
    _zenoh_args(r)
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(fn=cmd_run)

    dm = sub.add_parser("demo", help="the headline: direct force feedback goes unstable "
                        "from real transport latency",
                        description="Press the tool on a rigid table three times, in "
                        "realtime: direct force feedback (5.20) with K_F = 0.5 and 1.5 and "
                        "integral force feedback (5.22). Prints the measured loop delay, the "
                        "paper's and the sampled-data theory's verdicts and the measured "
                        "outcome side by side, and writes a plot of force against time. "
                        "Non-zero exit if a run disagrees with the paper.")
    scenario_args(dm, default="demo")
    dm.add_argument("--out", default="runs/demo", help="folder for the logs and the plot")
    dm.add_argument("--can", type=_can,
                    help="CAN bus: auto | loopback | socketcan:IFACE | virtual:NAME")
    _zenoh_args(dm)
    dm.add_argument("--no-progress", action="store_true", help="no progress bar")
    dm.set_defaults(fn=cmd_demo)

    sw = sub.add_parser("sweep", help="a grid of runs over one or two values: a stability map",
                        description="Run the scenario at every point of a grid (lockstep, "
                        "--workers at a time, progress bar), classify each run from its log "
                        "(stable, oscillating, bouncing, diverging), and write a PNG map "
                        "with the paper's continuous-time and the sampled-data boundaries "
                        "overlaid, plus a CSV; reports the share of points the theory got "
                        "right. Axis values: LO:HI:N (linear), LO:HI:N:log, or A,B,C; times "
                        "take s, ms or us.")
    scenario_args(sw, default="")
    sw.add_argument("--replot", metavar="DIR", help="redraw the map of a finished sweep "
                    "from DIR/sweep.json (no runs)")
    sw.add_argument("--vary", action="append", metavar="KEY=LO:HI:N",
                    help="an axis (once or twice), e.g. controller.k_f=0.2:3:12 or "
                    "link.command.delay=0:5ms:6")
    sw.add_argument("--variant", help="the scenario's variant to sweep (if it has any)")
    sw.add_argument("--workers", type=int, default=2, help="runs at the same time (2 cores)")
    sw.add_argument("--out", help="folder for logs, map.png and sweep.csv "
                    "(default runs/sweep-<id>)")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    _cluster_options(sw, "points")
    sw.set_defaults(fn=cmd_sweep)

    pr = sub.add_parser("predict", help="the theory's predictions for a scenario")
    scenario_args(pr)
    pr.set_defaults(fn=cmd_predict)

    pp = sub.add_parser("paper", help="reproduce the whole paper, row by row",
                        description="Run every row of the claims table (lockstep, two at a "
                        "time), print row | claim | predicted | measured | verdict, write a "
                        "Markdown report with a plot per row; non-zero exit if a row "
                        "disagrees. The rows are the scenarios whose [row] table says "
                        "paper = true.")
    pp.add_argument("--list", action="store_true",
                    help="list the rows, the kinds that judge each, and every kind there is")
    pp.add_argument("--only", action="append", metavar="ROW", help="run this row (repeatable)")
    pp.add_argument("--out", default="runs/paper", help="folder for logs, plots and report.md")
    pp.add_argument("--workers", type=int, default=2, help="rows run at the same time")
    pp.add_argument("--no-progress", action="store_true", help="no progress bar")
    _cluster_options(pp, "rows")
    pp.set_defaults(fn=cmd_paper)

    a = sub.add_parser("analyse", help="analyse an MCAP log of a run")
    a.add_argument("mcap", help="the run's .mcap file")
    a.add_argument("--json", action="store_true", help="machine-readable output")
    a.add_argument("--plot", help="latency histogram PNG (default: next to the log, "
                   "<name>.latency.png)")
    a.add_argument("--no-plot", action="store_true", help="do not write the latency plot")
    a.set_defaults(fn=cmd_analyse)

    rc = sub.add_parser("recover", help="a finished copy of an unfinished or damaged log",
                        description="Read an MCAP log front to back as far as it goes (a "
                        "run killed mid-way, a copy cut short) and write every schema, "
                        "channel, message and metadata record read to a finished, indexed "
                        "MCAP file, like `mcap recover`.")
    rc.add_argument("mcap", help="the damaged or unfinished .mcap file")
    rc.add_argument("--out", help="the copy (default <name>.recovered.mcap beside it)")
    rc.set_defaults(fn=cmd_recover)

    rp = sub.add_parser("replay", help="run a log's scenario again and compare",
                        description="Run the scenario recorded in a log's metadata again "
                        "(every value, the seed, the links' impairments) and compare the "
                        "recorded values; under lockstep they must be identical. Non-zero "
                        "exit if they differ or the run fails.")
    rp.add_argument("mcap", help="the log to replay")
    rp.add_argument("--out", help="the new log (default <name>.replay.mcap beside it)")
    rp.add_argument("--json", action="store_true", help="machine-readable output")
    rp.add_argument("--no-progress", action="store_true", help="no progress bar")
    rp.set_defaults(fn=cmd_replay)

    vc = sub.add_parser("vcan", help="virtual SocketCAN: up, down, status",
                        description="up: load the vcan module and create and raise the "
                        "interfaces (root); down: delete them (root); status: what the kernel "
                        "has and whether each interface is up (exit 1 if not). Where vcan0 "
                        "is up, the rig's CAN bus is socketcan:vcan0 by default.")
    vc.add_argument("action", choices=("up", "down", "status"))
    vc.add_argument("--name", default="vcan0", help="the (first) interface (default vcan0)")
    vc.add_argument("--count", type=int, default=1,
                    help="how many, numbered up from --name (default 1)")
    vc.set_defaults(fn=cmd_vcan)

    n = sub.add_parser("node", help="run one process of the rig (to join a rig elsewhere)")
    n.add_argument("name", choices=("plant", "sensor", "controller"))
    n.add_argument("--connect", required=True, help="the rig's router, tcp/HOST:PORT")
    n.add_argument("--allow-remote", action="store_true", help="allow a non-loopback router")
    n.add_argument("--config-json", help="resolved scenario as JSON (what the rig hands over)")
    n.add_argument("--scenario", help="or a scenario name/path")
    n.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")
    # not checked here: the orchestrator passes a resolved spec, and the plant, which needs
    # no CAN, must not pay python-can's import (minutes under the microVM's emulation)
    n.add_argument("--can", default="auto", help="CAN bus spec (sensor and controller)")
    n.add_argument("--prefix", type=_prefix, default="forcerig", metavar="NAME",
                   help="the rig's key prefix (its run's --prefix; default forcerig)")
    n.set_defaults(fn=cmd_node)

    tp = sub.add_parser("topics", help="list a running rig's keys: rate, type, encoding",
                        description="Listen to a running rig for a second (--seconds) and "
                        "list every key seen under its prefix with its rate, its message type "
                        "(bus/schema.py) and its Zenoh encoding, and the nodes that are up "
                        "(their liveliness tokens). The messages that travel only inside the "
                        "log batches (sensor/sample) are counted from the batches. The rig is "
                        "found by its state file in runs/.live, or by --port / --connect.")
    _rig_args(tp)
    tp.add_argument("--seconds", type=float, default=1.0, help="how long to listen (1 s)")
    tp.add_argument("--json", action="store_true", help="machine-readable output")
    tp.set_defaults(fn=cmd_topics)

    ec = sub.add_parser("echo", help="print a running rig's messages on a topic, as JSON lines",
                        description="Print every message on TOPIC of a running rig, one JSON "
                        "object a line, exactly as sent, until --count messages, Ctrl-C or "
                        "the end of the run. TOPIC is relative to the rig's prefix "
                        "(plant/state, event/*, '**') or a whole key. A log batch "
                        "(log/NODE) is decoded into the messages it carries; messages that "
                        "travel only in batches (sensor/sample) are taken from them. A reader "
                        "too slow for the rig drops the oldest on its own side rather than "
                        "slow the rig down.")
    ec.add_argument("topic", metavar="TOPIC", help="e.g. plant/state, controller/command, "
                    "sensor/sample, event/*, log/plant, '**'")
    _rig_args(ec)
    ec.add_argument("--count", "-n", type=int, default=0, metavar="N",
                    help="stop after N messages (default: until Ctrl-C or the run's end)")
    ec.add_argument("--timeout", type=float, default=0.0, metavar="SECONDS",
                    help="stop after SECONDS; exit 1 if fewer than --count messages (or none) "
                    "came by then (default: no timeout)")
    ec.add_argument("--with-key", action="store_true",
                    help='print {"key": ..., "msg": ...} (and "via": the log batch a message '
                    "came in) instead of the bare message")
    ec.set_defaults(fn=cmd_echo)

    sc = sub.add_parser("schema", help="the wire contract: keys, message schemas, the DBC",
                        description="Print, or write into --out DIR, everything a node of the "
                        "rig written without forcerig needs (in any language): every key "
                        "with its publisher, readers and payload, the JSON Schema of every "
                        "message, the Zenoh settings, the log batches' packing, the CAN "
                        "sensor's DBC and the loopback CAN hub's records, and the life of a "
                        "node from its liveliness token to its Stats. Start such a node in "
                        "place of the rig's own with forcerig run --external NODE.")
    sc.add_argument("--out", metavar="DIR", help="write keys.json, README.md, ft_sensor.dbc "
                    "and schema/<type>.json into DIR (default: print the README)")
    sc.add_argument("--prefix", type=_prefix, default="forcerig",
                    help="the rig's key prefix (forcerig; a run's --prefix)")
    sc.add_argument("--json", action="store_true", help="print keys.json instead")
    sc.set_defaults(fn=cmd_schema)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``forcerig`` console script."""
    # Ctrl-C / SIGINT stops a run cleanly even when started from a shell that made its
    # background jobs ignore SIGINT (the children inherit the handler's absence, too)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args))
    except RigError as exc:
        print(f"forcerig: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("forcerig: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
