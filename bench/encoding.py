"""What a Zenoh encoding costs the sender: 100k puts with and without one.

Every publication of the rig carries a Zenoh encoding (``application/json`` for the
schema's messages, ``application/octet-stream`` for the log batches). The hot path is at
1 kHz on a 2-core machine, so the encoding is set once, on the declared publisher, and
this measures what that costs against no encoding at all -- and against the ways not
taken: the encoding passed to every ``put``, and a schema name added to the encoding
(``application/json;forcerig.JointState``), which travels with every sample.

The publisher is this process, with the rig's publisher settings (express, reliable,
BLOCK) and session settings (``bus.wire.session``: peer, scouting off, shared memory off); a
subscriber in a child process takes every sample into a ``RingChannel(1)`` in Zenoh's own
threads (no Python per sample), so the sender pays the real send path to a real
receiver; a router in a second child is the rendezvous, as in the rig. The payload is a
JointState-sized JSON (~420 B). Per mode it reports, per put and as the median over the
rounds, the CPU of the calling thread (``time.thread_time``: what a node's loop pays),
of the whole process (Zenoh's own threads too) and the wall time; the modes are
interleaved in short rounds so that the machine's drifts spread over all of them. The children are
stopped by PID at the end.

    .venv/bin/python bench/encoding.py [--puts 20000] [--rounds 10]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import zenoh

from forcerig.bus.wire.session import free_port, open_session, wait_peers

KEY = "bench_encoding/plant/state"
PAYLOAD = json.dumps({"step": 123456, "t": 123.456, "seq": 123456, "send_ns": 10**18,
                      "q": [0.123456789] * 6, "dq": [0.0123456789] * 6,
                      "tau": [12.3456789] * 6, "cmd_step": 123455, "cmd_seq": 123455,
                      "cmd_recv_ns": 10**18, "mode": "run"}).encode()
JSON = zenoh.Encoding.APPLICATION_JSON
WITH_SCHEMA = zenoh.Encoding.APPLICATION_JSON.with_schema("forcerig.JointState")
#: mode -> (the publisher's encoding, the encoding given to each put)
MODES: dict[str, tuple[zenoh.Encoding | None, zenoh.Encoding | None]] = {
    "none": (None, None),
    "publisher: application/json": (JSON, None),
    "publisher: application/json;forcerig.JointState": (WITH_SCHEMA, None),
    "each put: application/json": (None, JSON),
}

SUBSCRIBER = """
import sys, time, zenoh
from forcerig.bus.wire.session import open_session
s = open_session(sys.argv[1])
sub = s.declare_subscriber(sys.argv[2], zenoh.handlers.RingChannel(1))
print("ready", flush=True)
for line in sys.stdin:  # "last": the encoding of the newest sample
    smp = sub.try_recv()
    print(str(smp.encoding) if smp is not None else "none", flush=True)
"""


def run_mode(session: zenoh.Session, mode: str, puts: int) -> tuple[float, float, float]:
    """The caller thread's CPU, the process's CPU and the wall time per put, us, of
    ``puts`` puts in ``mode``."""
    pub_enc, put_enc = MODES[mode]
    pub = session.declare_publisher(KEY, express=True, encoding=pub_enc,
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    reliability=zenoh.Reliability.RELIABLE)
    try:
        put = pub.put
        th0, cpu0, wall0 = time.thread_time(), time.process_time(), time.perf_counter()
        if put_enc is None:
            for _ in range(puts):
                put(PAYLOAD)
        else:
            for _ in range(puts):
                put(PAYLOAD, encoding=put_enc)
        th, cpu = time.thread_time() - th0, time.process_time() - cpu0
        wall = time.perf_counter() - wall0
    finally:
        pub.undeclare()
    return th / puts * 1e6, cpu / puts * 1e6, wall / puts * 1e6


def main() -> int:
    """Run the rounds and print the table (and the encoding the subscriber saw last)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--puts", type=int, default=20_000, help="puts per mode and round")
    p.add_argument("--rounds", type=int, default=10, help="rounds (modes interleaved)")
    p.add_argument("--no-subscriber", action="store_true",
                   help="nobody subscribes: only the API's own cost (nothing is sent)")
    args = p.parse_args()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "forcerig.bus.busproc", "--port",
                               str(port)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    sub: subprocess.Popen[str] | None = None
    try:
        assert router.stdout is not None
        assert router.stdout.readline().split() == ["ZENOH", endpoint]
        session = open_session(endpoint)
        if not args.no_subscriber:
            sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, KEY],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert sub.stdout is not None and sub.stdin is not None
            assert sub.stdout.readline().strip() == "ready"
            wait_peers(session, 1, 3.0)
        time.sleep(0.5)  # the subscription reaches us
        got: dict[str, list[tuple[float, float, float]]] = {m: [] for m in MODES}
        seen: dict[str, str] = {}
        run_mode(session, "none", args.puts // 10)  # warm-up
        for _ in range(args.rounds):
            for mode in MODES:
                got[mode].append(run_mode(session, mode, args.puts))
                time.sleep(0.05)
                if sub is None or sub.stdin is None or sub.stdout is None:
                    seen[mode] = "(no subscriber)"
                    continue
                sub.stdin.write("last\n")
                sub.stdin.flush()
                seen[mode] = sub.stdout.readline().strip()
        session.close()
        print(f"{args.puts} puts x {args.rounds} rounds a mode, {len(PAYLOAD)} B payload; "
              "median per put, us (in brackets: the difference to 'none')")
        print(f"{'mode':50s} {'caller thread CPU':>18s} {'process CPU':>16s} {'wall':>16s}"
              "  received as")
        base = [statistics.median(r[i] for r in got["none"]) for i in range(3)]
        for mode, runs in got.items():
            med = [statistics.median(r[i] for r in runs) for i in range(3)]
            cols = "".join(f" {m:8.2f} ({m - b:+6.2f})" for m, b in zip(med, base, strict=True))
            print(f"{mode:50s}{cols}  {seen[mode]}")
    finally:
        for proc in (sub, router):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
