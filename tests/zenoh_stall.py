"""A stalled Zenoh receiver: does every message still arrive, once, in order?

Two peer sessions opened as the rig opens them (``bus.wire.session``) meet at a router: one
publishes numbered payloads of SIZE bytes at RATE Hz (reliable, BLOCK, express -- the
settings of a node's log batches), the other is SIGSTOPped for STALL s mid-way, as a
recorder stalls when its process is stopped or throttled. Both run at SCHED_FIFO where
permitted, as the rig's realtime processes do. It prints one JSON line: what was sent,
what arrived, and which payloads came twice or not at all.

``--shm`` turns Zenoh's shared memory back on, which the rig turns off: on this machine
it put later messages in place of earlier ones in 4 runs of 5 (the module doc
of ``forcerig.bus.wire.session`` says why). ``tests/test_zenoh_stall.py`` runs it without.

    python tests/zenoh_stall.py [--shm] [--size 20000] [--rate 300] [--seconds 6]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import subprocess
import sys
import time
from collections import Counter

import zenoh

from forcerig.bus.timing.sched import best
from forcerig.bus.wire.session import PEER_LISTEN, free_port, zenoh_config

KEY = "forcerig-test/stall"
SEQ = struct.Struct("<Q")


def _session(endpoint: str, shm: bool, mode: str = "peer") -> zenoh.Session:
    cfg = (zenoh_config("peer", connect=[endpoint], listen=[PEER_LISTEN]) if mode == "peer"
           else zenoh_config("router", listen=[endpoint]))
    if shm:
        cfg.insert_json5("transport/shared_memory/enabled", "true")
    return zenoh.open(cfg)


def publish(endpoint: str, shm: bool, size: int, rate: float, seconds: float) -> None:
    """Send ``seconds`` of numbered payloads; print how many and the longest put."""
    best(50, 0)
    s = _session(endpoint, shm)
    pub = s.declare_publisher(KEY, express=True, congestion_control=zenoh.CongestionControl.BLOCK,
                              reliability=zenoh.Reliability.RELIABLE)
    time.sleep(1.0)  # the subscriber's declaration has reached us
    pad = b"x" * max(size - SEQ.size, 0)
    n, longest, t0 = 0, 0.0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        a = time.monotonic()
        pub.put(SEQ.pack(n) + pad)
        longest = max(longest, time.monotonic() - a)
        n += 1
        time.sleep(1.0 / rate)
    print(json.dumps({"sent": n, "longest_put_s": round(longest, 3)}), flush=True)
    time.sleep(2.0)  # what is queued leaves before the session closes
    s.close()


def subscribe(endpoint: str, shm: bool, seconds: float) -> None:
    """Take payloads for ``seconds``; print their numbers as runs of consecutive ones."""
    best(47, 0)
    s = _session(endpoint, shm)
    sub = s.declare_subscriber(KEY, zenoh.handlers.FifoChannel(1 << 16))
    got: list[int] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.005)
            continue
        got.append(SEQ.unpack_from(sample.payload.to_bytes())[0])
    runs: list[tuple[int, int]] = []
    for i, g in enumerate(got):
        if i and g == got[i - 1] + 1:
            runs[-1] = (runs[-1][0], g)
        else:
            runs.append((g, g))
    print(json.dumps({"got": len(got), "runs": runs}), flush=True)
    s.close()


def run(shm: bool, size: int, rate: float, seconds: float, stall: float) -> dict[str, object]:
    """Router here, publisher and subscriber as processes; stall the subscriber.

    The three share one setting of shared memory, as the rig's processes do."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _session(endpoint, shm, "router")
    me = [sys.executable, __file__, "--endpoint", endpoint, *(["--shm"] if shm else [])]
    procs: list[subprocess.Popen[str]] = []
    try:
        sub = subprocess.Popen([*me, "--role", "sub", "--seconds", str(seconds + stall + 5)],
                               stdout=subprocess.PIPE, text=True)
        procs.append(sub)
        time.sleep(0.5)
        pub = subprocess.Popen([*me, "--role", "pub", "--size", str(size), "--rate", str(rate),
                                "--seconds", str(seconds)], stdout=subprocess.PIPE, text=True)
        procs.append(pub)
        time.sleep(2.0)  # 1 s of set-up, 1 s of traffic
        os.kill(sub.pid, signal.SIGSTOP)
        time.sleep(stall)
        os.kill(sub.pid, signal.SIGCONT)
        sent = json.loads(pub.communicate(timeout=seconds + 30)[0])
        rx = json.loads(sub.communicate(timeout=seconds + stall + 30)[0])
    finally:
        for p in procs:  # only what this started, by PID
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                p.kill()
                p.wait()
        router.close()
    seqs = [n for a, b in rx["runs"] for n in range(a, b + 1)]
    counts = Counter(seqs)
    return {**sent, **rx, "shm": shm,
            "twice": sorted(n for n, c in counts.items() if c > 1)[:10],
            "never": sorted(set(range(sent["sent"])) - set(counts))[:10]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shm", action="store_true", help="Zenoh's shared memory on (rig: off)")
    ap.add_argument("--size", type=int, default=20000, help="payload bytes (default 20000)")
    ap.add_argument("--rate", type=float, default=300.0, help="payloads a second (300)")
    ap.add_argument("--seconds", type=float, default=6.0, help="publishing time (6 s)")
    ap.add_argument("--stall", type=float, default=3.0, help="SIGSTOP of the receiver (3 s)")
    ap.add_argument("--role", choices=("pub", "sub"), help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == "pub":
        publish(a.endpoint, a.shm, a.size, a.rate, a.seconds)
    elif a.role == "sub":
        subscribe(a.endpoint, a.shm, a.seconds)
    else:
        print(json.dumps(run(a.shm, a.size, a.rate, a.seconds, a.stall)))


if __name__ == "__main__":
    main()
