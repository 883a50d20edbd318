"""``forcerig doctor``: what this machine and this user give a realtime run, and what to
change (the report is ``rig/launch/machine.py``'s; this is its command line)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from forcerig.rig.launch import machine

DESCRIPTION = f"""\
What a realtime run (1 kHz on the wall clock) will get on this machine as this user, and
what to change. Each of the rig's processes asks, best first, for SCHED_FIFO (root,
CAP_SYS_NICE, or an RLIMIT_RTPRIO at least its priority), else a short custom slice of
the fair scheduler (EEVDF, Linux >= 6.12: plant, sensor and controller only), else the
default. This says what each would get here, the kernel's realtime throttling, the host
over a short sample (steal, other processes' CPU), the causes a run would miss its timing
by, with their remedies, and a one-line verdict. It changes nothing and exits 0.

A plain user gets SCHED_FIFO once root has run `sudo ./dev realtime-setup USER`, once
(a group `{machine.REALTIME_GROUP}`, rtprio {machine.REALTIME_RTPRIO} in
/{machine.LIMITS_FILE}), and the user has logged in again."""


def add_doctor(sub: Any) -> None:
    """The ``doctor`` subcommand's options."""
    d = sub.add_parser("doctor", help="what a realtime run gets on this machine, as this "
                       "user, and what to change", description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    d.add_argument("--sample", type=float, default=1.0, metavar="SECONDS",
                   help="how long to watch the host's steal and other processes' CPU "
                   "(default 1; 0: not at all)")
    d.add_argument("--priority", type=int, default=machine.DEFAULT_RT_PRIORITY, metavar="N",
                   help="the run's base SCHED_FIFO priority to predict for (the scenario "
                   f"key run.rt_priority; default {machine.DEFAULT_RT_PRIORITY})")
    d.add_argument("--slice", type=int, default=machine.DEFAULT_SLICE_US, metavar="US",
                   help="the loop nodes' custom slice to predict for (run.rt_slice_us; "
                   f"default {machine.DEFAULT_SLICE_US})")
    d.add_argument("--json", action="store_true", help="machine-readable output")
    d.set_defaults(fn=cmd_doctor)


def cmd_doctor(args: argparse.Namespace) -> int:
    """forcerig doctor: the report, as text or JSON; always exit 0 (it only reports)."""
    if args.sample < 0 or args.priority < 0 or args.slice < 0:
        from forcerig.errors import RigError

        raise RigError("--sample, --priority and --slice take numbers >= 0")
    r = machine.doctor_report(args.priority, args.slice, args.sample)
    print(json.dumps(r.to_dict(), indent=2) if args.json else machine.format_report(r))
    return 0
