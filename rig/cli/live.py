"""``forcerig topics`` and ``echo``: a running rig's keys and messages."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from forcerig.errors import RigError
from forcerig.rig.cli import options as opt


def add_topics(sub: Any) -> None:
    """The ``topics`` subcommand's options."""
    tp = sub.add_parser("topics", help="list a running rig's keys: rate, type, encoding",
                        description="Listen to a running rig for a second (--seconds) and "
                        "list every key seen under its prefix with its rate, its message type "
                        "(bus/wire/schema.py) and its Zenoh encoding, and the nodes that are up "
                        "(their liveliness tokens). The messages that travel only inside the "
                        "log batches (sensor/sample) are counted from the batches. The rig is "
                        "found by its state file in runs/.live, or by --port / --connect.")
    opt.rig_args(tp)
    tp.add_argument("--seconds", type=float, default=1.0, help="how long to listen (1 s)")
    tp.add_argument("--json", action="store_true", help="machine-readable output")
    tp.set_defaults(fn=cmd_topics)


def cmd_topics(args: argparse.Namespace) -> int:
    """forcerig topics: the keys of a running rig, their rates, types and encodings."""
    from forcerig.rig.recording.watch import (
        connect_reader,
        format_topics,
        topics_json,
        watch_topics,
    )

    if not 0 < args.seconds <= 3600:
        raise RigError(f"--seconds {args.seconds:g}: allowed: more than 0, at most 3600")
    endpoint, prefix, rig = opt.live_rig(args)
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


def add_echo(sub: Any) -> None:
    """The ``echo`` subcommand's options."""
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
    opt.rig_args(ec)
    ec.add_argument("--count", "-n", type=int, default=0, metavar="N",
                    help="stop after N messages (default: until Ctrl-C or the run's end)")
    ec.add_argument("--timeout", type=float, default=0.0, metavar="SECONDS",
                    help="stop after SECONDS; exit 1 if fewer than --count messages (or none) "
                    "came by then (default: no timeout)")
    ec.add_argument("--with-key", action="store_true",
                    help='print {"key": ..., "msg": ...} (and "via": the log batch a message '
                    "came in) instead of the bare message")
    ec.set_defaults(fn=cmd_echo)


def cmd_echo(args: argparse.Namespace) -> int:
    """forcerig echo TOPIC: every message on a topic of a running rig, as JSON lines."""
    from forcerig.rig.recording.watch import connect_reader, echo, topic_key

    if args.count < 0:
        raise RigError(f"--count {args.count}: allowed: 0 (no end) or more")
    if args.timeout < 0:
        raise RigError(f"--timeout {args.timeout:g}: allowed: 0 (none) or more seconds")
    endpoint, prefix, rig = opt.live_rig(args)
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
