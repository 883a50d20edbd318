"""``forcerig run``, ``demo`` and ``node``: the commands that start the rig's processes."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from forcerig.errors import ConfigError, RigError
from forcerig.rig import scenario as scen_mod
from forcerig.rig.cli import options as opt


def add_run(sub: Any) -> None:
    """The ``run`` subcommand's options."""
    r = sub.add_parser("run", help="run an experiment across the three processes",
                       description="Start a Zenoh router on loopback (or use --router's), "
                       "spawn plant, sensor and controller, run every variant of the scenario "
                       "with a progress bar, record everything to MCAP and compare with the "
                       "theory. While it runs, forcerig topics and forcerig echo (from the "
                       "same folder) show its messages.")
    opt.scenario_args(r)
    r.add_argument("--out", type=opt.log_file,
                   help="MCAP file (default runs/<id>.mcap; variants add .<name>)")
    r.add_argument("--external", action="append", choices=("plant", "sensor", "controller"),
                   help="do not spawn this node: wait for one started elsewhere")
    opt.zenoh_args(r)
    opt.transport_arg(r, "zenoh", probes=True)
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(fn=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    """forcerig run: every variant of the scenario, then the verdict of its claim."""
    from forcerig.rig.experiments.experiment import run_scenario

    scen = opt.load(args)
    out = Path(args.out) if args.out else Path("runs") / f"{scen.run.id}.mcap"
    setup = opt.run_setup(args)
    if (code := opt.elsewhere(args, setup)) is not None:
        return code
    with opt.live(args) as live:
        report = run_scenario(scen, out, setup, progress=not args.no_progress, live=live)
    if args.json:
        print(opt.flags_named(json.dumps(report.to_dict(), indent=2), args.flags))
    else:
        print(opt.flags_named(report.text(), args.flags))
    return 0 if report.ok else 1


def add_demo(sub: Any) -> None:
    """The ``demo`` subcommand's options."""
    dm = sub.add_parser("demo", help="the headline: direct force feedback goes unstable "
                        "from real transport latency",
                        description="Press the tool on a rigid table three times, in "
                        "realtime: direct force feedback (5.20) with K_F = 0.5 and 1.5 and "
                        "integral force feedback (5.22). Prints the measured loop delay, the "
                        "run's timing (late steps, clock slips, the F/T sample's age), the "
                        "paper's verdict, the sampled-data theory's at the run's own timing "
                        "(its delays replayed) and the measured outcome side by side, and "
                        "writes a plot of force against time. Non-zero exit if a run "
                        "disagrees, or if the theory at its timing cannot stand for it "
                        "(TIMING NOT MET, with (a), (b) or (c)).")
    opt.scenario_args(dm, default="demo")
    opt.arm_arg(dm, "demo")
    dm.add_argument("--out", default=None,
                    help="folder for the logs and the plot (default runs/demo, and "
                    "runs/demo-ARM for another arm)")
    opt.zenoh_args(dm)
    opt.transport_arg(dm, "zenoh")
    dm.add_argument("--no-progress", action="store_true", help="no progress bar")
    dm.set_defaults(fn=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    """forcerig demo: direct vs integral force feedback with real transport latency."""
    from forcerig.rig.experiments.demo import run_demo, table
    from forcerig.rig.experiments.experiment import timing_causes
    from forcerig.rig.judging.timing import not_met_verdict

    if args.arm != "puma560":  # that arm's demo (scenarios/ARM/demo.toml), or its NAME
        if args.scenario.endswith(".toml"):
            raise ConfigError(f"--arm {args.arm} runs that arm's scenarios by name; give a "
                              "name (demo) or leave --arm out for a file of your own",
                              file=args.scenario)
        args.scenario = f"{args.arm}/{args.scenario}"
    args.out = args.out or ("runs/demo" if args.arm == "puma560" else f"runs/demo-{args.arm}")
    scen = opt.load(args)
    t0 = time.monotonic()
    setup = opt.run_setup(args)
    if (code := opt.elsewhere(args, setup)) is not None:
        return code
    with opt.live(args) as live:
        rows, fig, report = run_demo(scen, Path(args.out), setup,
                                     progress=not args.no_progress, live=live)
    failed = [f"{n}: {r.failure}" for n, r in report.runs.items() if not r.ok]
    lockstep = demo_lockstep(scen, rows)
    causes = {n: timing_causes(report.runs[n], cmd) for n, cmd in lockstep.items()}
    if args.json:
        print(opt.flags_named(json.dumps({"rows": [r.to_dict() | {"causes": [
            c.to_dict() for c in causes.get(r.variant, [])]} for r in rows],
                                          "plot": str(fig), "failed": failed}, indent=2),
                              args.flags))
    else:
        print(f"\n{scen.run.title} ({scen.run.clock}, {time.monotonic() - t0:.0f} s)")
        print(f"  claim: {scen.run.claim}\n")
        print(table(rows))
        from forcerig.rig.experiments.experiment import causes_text, host_figures

        for name, cmd in lockstep.items():
            print(f"  why {name} missed its timing{host_figures(report.runs[name])}:")
            print(causes_text(report.runs[name], cmd, "    "))
        for f in failed:
            print(opt.flags_named(f"RUN FAILED: {f}", args.flags))
        print(f"\nplot: {fig}\nlogs: {args.out}/")
        late = [r for r in rows if not r.timing_ok]
        ok = rows and all(r.ok for r in rows) and not failed and not late
        if late:
            print("verdict: " + not_met_verdict([r.variant for r in late],
                                                "the claims were"))
        else:
            print("verdict: the paper's claims " + ("REPRODUCED" if ok else "NOT REPRODUCED"))
        if not ok and not late:
            print("  (a run that disagrees is a finding: see its log with forcerig analyse)")
    return 0 if rows and all(r.ok and r.timing_ok for r in rows) and not failed else 1


def demo_lockstep(scen: Any, rows: list[Any]) -> dict[str, str]:
    """For each demo run that missed its timing, the lockstep command that runs the demo
    with the loop delay it measured injected."""
    from forcerig.rig.experiments.experiment import lockstep_command

    return {r.variant: lockstep_command(scen, round(r.delay_p50), "demo")
            for r in rows if not r.timing_ok}


def add_node(sub: Any) -> None:
    """The ``node`` subcommand's options."""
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
    n.add_argument("--prefix", type=opt.prefix, default="forcerig", metavar="NAME",
                   help="the rig's key prefix (its run's --prefix; default forcerig)")
    n.set_defaults(fn=cmd_node)


def cmd_node(args: argparse.Namespace) -> int:
    """forcerig node: one process of the rig (the orchestrator spawns these)."""
    from forcerig.bus.wire.session import check_endpoint

    check_endpoint(args.connect, allow_remote=args.allow_remote)
    if args.config_json:
        try:
            text = Path(args.config_json).read_text()
        except OSError as exc:
            raise ConfigError(f"--config-json {args.config_json}: {exc.strerror}") from exc
        scen = scen_mod.from_json(text)
    elif args.scenario:
        scen = scen_mod.load(args.scenario, opt.overrides(args.set))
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
