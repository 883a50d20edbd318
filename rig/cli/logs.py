"""``forcerig analyse``, ``recover``, ``replay`` and ``export``: what a log of a run says, a
finished copy of a damaged one, the run again, and the log in a ROS 2 bag."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from forcerig.errors import RigError


def add_analyse(sub: Any) -> None:
    """The ``analyse`` subcommand's options."""
    a = sub.add_parser("analyse", help="analyse an MCAP log of a run")
    a.add_argument("mcap", help="the run's .mcap file")
    a.add_argument("--json", action="store_true", help="machine-readable output")
    a.add_argument("--plot", help="latency histogram PNG (default: next to the log, "
                   "<name>.latency.png)")
    a.add_argument("--no-plot", action="store_true", help="do not write the latency plot")
    a.set_defaults(fn=cmd_analyse)


def cmd_analyse(args: argparse.Namespace) -> int:
    """forcerig analyse: figures from one MCAP log."""
    from forcerig.rig.judging.verdict import analyse_log, format_analysis
    from forcerig.rig.metrics.analysis import ANALYSED, read_log

    log = read_log(Path(args.mcap), ANALYSED)  # the fields the figures read, no more
    if "scenario" not in log.metadata.get("forcerig", {}):
        raise RigError(f"{args.mcap}: no run's scenario in it ({log.read} messages read"
                       + (f"; {log.damage}" if log.damage else "") + "): not a forcerig log, "
                       "or one cut before its first metadata record")
    if log.damage:
        print(f"[analyse] {args.mcap}: {log.damage}; analysing the {log.read} messages "
              "read (forcerig recover LOG writes a finished copy)", file=sys.stderr)
    res = analyse_log(log)
    if not args.no_plot:
        from forcerig.rig.judging.plot import plot_latency

        png = Path(args.plot) if args.plot else Path(args.mcap).with_suffix(".latency.png")
        res.latency_plot = str(plot_latency(log, png))
    print(json.dumps(res.to_dict(), indent=2) if args.json else format_analysis(res))
    if not args.json and res.latency_plot:
        print(f"  latency plot: {res.latency_plot}")
    return 0


def add_recover(sub: Any) -> None:
    """The ``recover`` subcommand's options."""
    rc = sub.add_parser("recover", help="a finished copy of an unfinished or damaged log",
                        description="Read an MCAP log front to back as far as it goes (a "
                        "run killed mid-way, a copy cut short) and write every schema, "
                        "channel, message and metadata record read to a finished, indexed "
                        "MCAP file, like `mcap recover`.")
    rc.add_argument("mcap", help="the damaged or unfinished .mcap file")
    rc.add_argument("--out", help="the copy (default <name>.recovered.mcap beside it)")
    rc.set_defaults(fn=cmd_recover)


def cmd_recover(args: argparse.Namespace) -> int:
    """forcerig recover: a finished copy of an unfinished or damaged log."""
    from forcerig.rig.metrics.analysis import recover

    src, out = _log_and_out(args, f".recovered{Path(args.mcap).suffix}")
    if out.resolve() == src.resolve():
        raise RigError(f"--out {out}: that is the log itself; give another file")
    n, damage = recover(src, out)
    print(f"{src}: {damage or 'a finished log, nothing to recover'}; wrote {n} messages to "
          f"{out}")
    return 0


def _log_and_out(args: argparse.Namespace, ending: str) -> tuple[Path, Path]:
    """The log a command reads (refused if there is none) and what it writes: ``--out``,
    or the log's name with ``ending`` beside it."""
    src = Path(args.mcap)
    if not src.is_file():
        raise RigError(f"no such log: {src}")
    return src, Path(args.out) if args.out else src.with_name(src.stem + ending)


def add_export(sub: Any) -> None:
    """The ``export`` subcommand's options."""
    ex = sub.add_parser(
        "export", help="a log as a ROS 2 bag (ros2 bag play, rviz, PlotJuggler)",
        description="Write a run's log in another tool's format. ros2: a rosbag2 (MCAP "
        "storage, CDR) of standard ROS 2 messages -- /joint_states, /tf, "
        "/robot_description, /ft_sensor/wrench and /ft_sensor/wrench_true, /can/rx "
        "(can_msgs/Frame), /controller/command, /controller/f_des, /plant/loop_delay -- "
        "stamped with the log's times (a lockstep run plays at simulated time).")
    ex.add_argument("format", choices=["ros2"], help="the format: ros2 (a rosbag2 folder)")
    ex.add_argument("mcap", help="the run's finished log (.mcap)")
    ex.add_argument("-o", "--out", help="the bag's folder, which must not exist (default: "
                    "<name>.ros2 beside the log)")
    ex.add_argument("--no-progress", action="store_true", help="no progress lines")
    ex.set_defaults(fn=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    """forcerig export: a log as a ROS 2 bag."""
    from forcerig.rig.recording.ros2bag import export_ros2

    src, out = _log_and_out(args, ".ros2")

    def say(n: int, total: int) -> None:
        print(f"[export] {n} of {total} messages", file=sys.stderr, flush=True)

    bag = export_ros2(src, out, progress=None if args.no_progress else say)
    print(f"{src}: wrote the ROS 2 bag {out} ({sum(bag.counts.values())} messages)")
    for topic, n in bag.counts.items():
        print(f"  {topic:26s} {n}")
    print(f"  play it: ros2 bag play {out}")
    return 0


def add_replay(sub: Any) -> None:
    """The ``replay`` subcommand's options."""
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


def cmd_replay(args: argparse.Namespace) -> int:
    """forcerig replay: run a log's scenario again and compare the recorded values."""
    from forcerig.rig.experiments.replay import replay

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
