"""The ``forcerig`` command: run experiments, predict, analyse, run single nodes.

Argument parsing lives only in this package: each subcommand's parser is beside its
handler (``runs``, ``studies``, ``logs``, ``live``, ``wire``, ``doctor``), over what they
share (``options``); every handler calls a ``main``-style function with a validated
configuration, and errors raised below name no flag.
"""

from __future__ import annotations

import argparse
import signal
import sys

from forcerig import __version__
from forcerig.errors import RigError
from forcerig.rig.cli import doctor, live, logs, runs, studies, wire
from forcerig.rig.cli.options import flags_named, parser_flags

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
  forcerig export ros2 runs/III-1.mcap     # ... as a ROS 2 bag: ros2 bag play runs/III-1.ros2
  forcerig node plant --connect tcp/127.0.0.1:7447 --config-json cfg.json
  forcerig run III-1 --prefix rig-a --router tcp/127.0.0.1:7447  # share a router
  forcerig topics                          # a running rig's keys, rates, types
  forcerig echo plant/state --count 3      # its messages as JSON lines
  forcerig schema --out /tmp/contract      # the wire contract, to write a node of your own
  forcerig run III-1 --external controller # ... and run the rig with it in the controller's place
  forcerig doctor                          # what a realtime run gets here, and what to change
"""

#: The subcommands in the order ``--help`` lists them: each adds its parser and handler.
SUBCOMMANDS = (runs.add_run, runs.add_demo, studies.add_sweep, studies.add_predict,
               studies.add_paper, logs.add_analyse, logs.add_recover, logs.add_replay,
               logs.add_export,
               wire.add_vcan, runs.add_node, live.add_topics, live.add_echo, wire.add_schema,
               doctor.add_doctor)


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
    for add in SUBCOMMANDS:
        add(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``forcerig`` console script."""
    # Ctrl-C / SIGINT stops a run cleanly even when started from a shell that made its
    # background jobs ignore SIGINT (the children inherit the handler's absence, too)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.flags = parser_flags(parser)  # the handlers say a run's failure with them too
    try:
        return int(args.fn(args))
    except RigError as exc:  # what is said below the CLI names options: said as our flags
        print(f"forcerig: error: {flags_named(str(exc), args.flags)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("forcerig: interrupted", file=sys.stderr)
        return 130
