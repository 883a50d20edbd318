"""``forcerig sweep``, ``paper`` and ``predict``: many runs (a map, the paper) and the theory."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from forcerig.errors import RigError
from forcerig.rig import scenario as scen_mod
from forcerig.rig.cli import options as opt


def _show(v: Any) -> str:
    """A prediction's value, rounded for reading."""
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    return str(v)


def add_sweep(sub: Any) -> None:
    """The ``sweep`` subcommand's options."""
    sw = sub.add_parser("sweep", help="a grid of runs over one to three values: a stability map",
                        description="Run the scenario at every point of a grid (lockstep, "
                        "--workers at a time, progress bar), classify each run from its log "
                        "(stable, oscillating, bouncing, diverging), and write a PNG map "
                        "with the paper's continuous-time and the sampled-data boundaries "
                        "overlaid, plus a CSV and a Parquet table of the points; reports the "
                        "share of points the theory got right, away from its boundary and "
                        "next to it. A third --vary makes a cube, drawn as one slice per "
                        "value of the third axis. Each point's result is kept as it comes "
                        "(OUT/points): started again, a sweep runs only the points it lacks. "
                        "Axis values: LO:HI:N (linear), LO:HI:N:log, or A,B,C; times take s, "
                        "ms or us.",
                        epilog="example: forcerig sweep sweep-integral --vary "
                        "controller.k_f=4:16:4 --vary link.command.delay=0:6ms:4 --vary "
                        "environment.k_e=1e4,1e5,3e5 --cluster dask",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    opt.scenario_args(sw, default="")
    sw.add_argument("--replot", metavar="DIR", help="redraw the map of a finished sweep "
                    "from DIR/sweep.json (no runs)")
    sw.add_argument("--vary", action="append", metavar="KEY=LO:HI:N",
                    help="an axis (one to three times: x, y, then the slices), e.g. "
                    "controller.k_f=0.2:3:12, link.command.delay=0:5ms:6 or "
                    "environment.k_e=1e4,1e5,3e5")
    sw.add_argument("--variant", help="the scenario's variant to sweep (if it has any)")
    sw.add_argument("--workers", type=int, default=2, help="runs at the same time (2 cores)")
    sw.add_argument("--out", help="folder for logs, map.png, sweep.csv and sweep.parquet "
                    "(default runs/sweep-<id>)")
    sw.add_argument("--fresh", action="store_true", help="run every point again, even those "
                    "an earlier start in --out kept")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    opt.transport_arg(sw, "inproc")
    opt.cluster_options(sw, "points")
    sw.set_defaults(fn=cmd_sweep)


def say_transport(transport: str, what: str) -> None:
    """The one line a study prints about the transport its runs take."""
    if transport == "inproc":
        print(f"[rig] transport: inproc (each {what}'s nodes stepped in one process, bit for "
              "bit what the distributed rig records; --transport zenoh runs them on the rig)",
              file=sys.stderr, flush=True)
    else:
        print(f"[rig] transport: zenoh (each {what} on the distributed rig)", file=sys.stderr,
              flush=True)


def cmd_sweep(args: argparse.Namespace) -> int:
    """forcerig sweep: a grid of lockstep runs, a stability map, a CSV."""
    from forcerig.rig.experiments.sweep import (
        parse_vary,
        plot_map,
        read_json,
        run_sweep,
        summary,
        write_csv,
        write_json,
        write_parquet,
    )

    if args.replot:
        sw = read_json(Path(args.replot) / "sweep.json")
        print(summary(sw))
        print(f"map: {plot_map(sw, Path(args.replot) / 'map.png')}")
        return 0
    if not args.scenario:
        raise RigError("forcerig sweep: give a SCENARIO (or --replot DIR)")
    scen = opt.load(args)
    if args.variant:
        scen = scen_mod.variant(scen, args.variant)
    elif scen.variants:
        raise RigError(f"{scen.run.id} has variants ({', '.join(scen.variants)}): "
                       "choose one with --variant")
    if not 1 <= len(args.vary or []) <= 3:
        raise RigError("give one to three --vary KEY=LO:HI:N (the map's axes: x, y, slices)")
    axes = [parse_vary(v, scen) for v in args.vary]
    if len({a.key for a in axes}) < len(axes):
        raise RigError("each --vary must name another key")
    scheduler = opt.cluster_args(args)
    out = Path(args.out or f"runs/sweep-{scen.run.id}")
    say_transport(opt.transport_of(args), "point")
    sw = run_sweep(scen, axes, out, workers=args.workers, progress=not args.no_progress,
                   cluster=args.cluster, scheduler=scheduler,
                   allow_remote=args.allow_remote_scheduler, fresh=args.fresh,
                   transport=opt.transport_of(args))
    csv_path = write_csv(sw, out / "sweep.csv")
    parquet = write_parquet(sw, out / "sweep.parquet")
    write_json(sw, out / "sweep.json")
    png = plot_map(sw, out / "map.png")
    if args.json:
        print(json.dumps({"points": sw.points, "accuracy": sw.accuracy(), "csv": str(csv_path),
                          "parquet": str(parquet), "map": str(png), "wall_s": sw.wall_s,
                          "resumed": sw.resumed}, indent=2, default=str))
    else:
        print(summary(sw))
        if sw.resumed:
            print(f"{sw.resumed} of {len(sw.points)} points kept from an earlier start in "
                  f"{out} (--fresh runs them again)")
        print(f"map: {png}\ntable: {csv_path}, {parquet}")
    return 0 if sw.accuracy()["failed_runs"] == 0 else 1


def add_paper(sub: Any) -> None:
    """The ``paper`` subcommand's options."""
    pp = sub.add_parser("paper", help="reproduce the whole paper, row by row",
                        description="Run every row of the claims table (lockstep, two at a "
                        "time), print row | claim | predicted | measured | verdict, write a "
                        "Markdown report with a plot per row; non-zero exit if a row "
                        "disagrees. The rows are the scenarios whose [row] table says "
                        "paper = true.")
    pp.add_argument("--list", action="store_true",
                    help="list the rows, the kinds that judge each, and every kind there is")
    pp.add_argument("--only", action="append", metavar="ROW", help="run this row (repeatable)")
    pp.add_argument("--out", default=None, help="folder for logs, plots and report.md "
                    "(default runs/paper, and runs/paper-ARM for another arm)")
    opt.arm_arg(pp, "rows (every row of the paper its scenarios have)")
    pp.add_argument("--workers", type=int, default=2, help="rows run at the same time")
    pp.add_argument("--no-progress", action="store_true", help="no progress bar")
    opt.transport_arg(pp, "zenoh", probes=True)
    opt.cluster_options(pp, "rows")
    pp.set_defaults(fn=cmd_paper)


def cmd_paper(args: argparse.Namespace) -> int:
    """forcerig paper: the whole claims table (or --only rows), table and report."""
    from forcerig.rig.experiments.paper import listing, markdown, run_paper, table
    from forcerig.rig.judging.rows import paper_rows

    folder = scen_mod.arm_scenarios(args.arm)
    known = list(paper_rows(folder))
    if args.list:
        print(listing(folder))
        return 0
    rows = args.only or known
    unknown = [r for r in rows if r not in known]
    if unknown:
        raise RigError(f"--only {unknown[0]!r}: not a row; rows: {', '.join(known)}")
    scheduler = opt.cluster_args(args)
    outdir = Path(args.out or ("runs/paper" if args.arm == "puma560"
                               else f"runs/paper-{args.arm}"))
    t0 = time.monotonic()
    if args.arm != "puma560":
        print(f"{args.arm}: the rows its scenarios have ({folder}): {', '.join(known)}")
    results = run_paper(rows, outdir, workers=args.workers, progress=not args.no_progress,
                        cluster=args.cluster, scheduler=scheduler,
                        allow_remote=args.allow_remote_scheduler, transport=args.transport,
                        folder=folder)
    print(table(results, folder))
    report = outdir / "report.md"
    report.write_text(markdown(results, outdir, folder))
    bad = [r["id"] for r in results if not r.get("ok")]
    print(f"{len(results) - len(bad)} of {len(results)} rows agree "
          f"({time.monotonic() - t0:.0f} s); report: {report}")
    if bad:
        print(f"rows that disagree or failed: {', '.join(bad)}")
    return 1 if bad else 0


def add_predict(sub: Any) -> None:
    """The ``predict`` subcommand's options."""
    pr = sub.add_parser("predict", help="the theory's predictions for a scenario")
    opt.scenario_args(pr)
    pr.set_defaults(fn=cmd_predict)


def cmd_predict(args: argparse.Namespace) -> int:
    """forcerig predict: the theory's predictions for each variant."""
    from forcerig.rig.experiments.experiment import predict_scenario

    scen = opt.load(args)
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
