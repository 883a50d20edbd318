"""The rig's bus as a process of its own: the Zenoh router and the loopback CAN hub.

Every hop of the rig goes through them, so they must not share an interpreter or a
CPU priority with anything slow: inside the orchestrator, next to the MCAP writer, the
CAN hub's relay waited for the GIL (up to 5 ms a frame) and the router's threads ran
at normal priority behind the SCHED_FIFO nodes. ``python -m forcerig.bus.busproc`` starts
them, prints ``ZENOH tcp/127.0.0.1:PORT`` and (with ``--can-hub``) ``CANHUB
127.0.0.1:PORT`` on stdout, then ``CLIENTS n`` whenever the number of CAN clients
changes (and ``SCHED`` with the scheduling it was granted, ``bus.timing.sched``), and runs
until SIGINT/SIGTERM or until its stdin closes (its parent died).
The router listens on loopback only (or, with ``--host``, on the one address of its
host given: ``--hosts netns``), and on more endpoints only when given them on
purpose (``--listen``); ``--no-zenoh`` runs the CAN hub alone, for a rig that uses a
router of its own (``forcerig run --router``).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from forcerig.bus.can.canloop import CanHub
from forcerig.bus.runtime.node import ORPHAN_EXIT, end_within, exit_code
from forcerig.bus.timing import sched
from forcerig.bus.wire.session import start_router
from forcerig.errors import BusError


def _say(line: str) -> None:
    """Tell the parent a line on stdout; a parent gone (broken pipe) is no error here."""
    try:
        print(line, flush=True)
    except (BrokenPipeError, OSError):
        # nobody reads any more: stdout goes nowhere, so the exit's flush cannot fail
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def main(argv: list[str] | None = None) -> int:
    """Run router (and hub) until told to stop."""
    p = argparse.ArgumentParser(prog="python -m forcerig.bus.busproc", description=__doc__)
    p.add_argument("--host", default="127.0.0.1",
                   help="the address the router listens on for the rig (default 127.0.0.1; "
                   "another host's address under --hosts netns)")
    p.add_argument("--port", type=int, default=0, help="router TCP port on --host (0 = free)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="the router also listens here (repeatable), e.g. tcp/0.0.0.0:7448")
    p.add_argument("--no-zenoh", action="store_true",
                   help="no router (the rig uses one of its own): the CAN hub only")
    p.add_argument("--can-hub", action="store_true", help="also run the loopback CAN hub")
    p.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority (0 = none)")
    p.add_argument("--nice", type=int, default=0,
                   help="without SCHED_FIFO: off the loop, it gives way (this nice value, "
                   "then SCHED_IDLE: bus.timing.sched.give_way); 0: it does not")
    args = p.parse_args(argv)
    # before the router: its threads inherit it (no custom slice: it is off the loop's
    # critical path but for the CAN hub's relay; without SCHED_FIFO it gives way)
    granted = sched.best(args.priority, 0, args.nice) if args.priority or args.nice else None
    stop = threading.Event()
    signalled = [0]  # a signal's stop is reported in the exit code (bus.runtime.node.exit_code)

    def on_signal(signum: int, _frame: object) -> None:
        # only a flag: setting the Event here could re-enter its lock and deadlock
        signalled[0] = signalled[0] or signum

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    signal.signal(signal.SIGALRM, signal.SIG_DFL)  # end_within: the kernel's own action

    def watch_stdin() -> None:
        sys.stdin.read()  # EOF: the parent is gone
        end_within(ORPHAN_EXIT)  # a router's close may wait on a LAN that went with it
        stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    router = None
    if not args.no_zenoh:
        try:
            router, endpoint = start_router(args.host, port=args.port, listen=args.listen)
        except BusError as exc:  # a port taken, an address not of this host: say why
            _say(f"ERROR {exc}")
            return 1
        _say(f"ZENOH {endpoint}")
    hub = CanHub() if args.can_hub else None
    if hub is not None:
        _say(f"CANHUB {hub.address}")
    if granted is not None:
        _say(f"SCHED {granted.text()}")
    clients = -1
    try:
        while not stop.wait(0.005) and not signalled[0]:
            if hub is not None and hub.n_clients != clients:
                clients = hub.n_clients
                _say(f"CLIENTS {clients}")
    finally:
        if hub is not None:
            hub.close()
            _say(f"CANHUB closed {hub.stats}")
        if router is not None:
            router.close()
    return exit_code(0, signalled[0])


if __name__ == "__main__":
    sys.exit(main())
