"""Benchmark: what Foxglove's view costs the realtime rig.

Three cases, one after the other in each round, on the demo's base case in realtime:

- ``off``: ``run.viz_rate=0``, the rig's own channels only (the rig before Foxglove's view);
- ``log``: the default: Foxglove's view in the log, which a realtime run not watched live
  gets after the run (``rig.recorder.add_view``), so this should cost nothing in the window;
- ``live``: ``--foxglove`` and a WebSocket client (a child process of this script,
  ``websockets``) subscribed to every channel the server advertises: the view is drawn and
  served during the run.

It prints each run's figures (bench/realtime.py's: CPU per process over the window, the
share of commands applied one sample after their state) and, as medians over the rounds,
each case's cores and its ratio to ``off`` measured in the same round. Everything it starts
is its own child, stopped by PID.

    .venv/bin/python bench/foxglove.py [--runs 3] [--seconds 20]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import realtime

CASES = ("off", "log", "live")


def client(url: str, out: str) -> None:
    """Subscribe to every advertised channel; on SIGTERM write what came to ``out``."""
    import websockets

    got = {"messages": 0, "bytes": 0, "channels": 0}
    stop = asyncio.Event()

    async def main() -> None:
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
        while not stop.is_set():
            try:
                ws = await websockets.connect(url, subprotocols=[
                    websockets.Subprotocol("foxglove.sdk.v1"),
                    websockets.Subprotocol("foxglove.websocket.v1")], max_size=None)
                break
            except OSError:
                await asyncio.sleep(0.05)
        else:
            return
        n = 0
        async with ws:
            while not stop.is_set():
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    break
                if isinstance(raw, str):
                    msg = json.loads(raw)
                    if msg.get("op") == "advertise":
                        subs = []
                        for ch in msg["channels"]:
                            n += 1
                            subs.append({"id": n, "channelId": ch["id"]})
                        got["channels"] = n
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    got["messages"] += 1
                    got["bytes"] += len(raw)

    asyncio.run(main())
    Path(out).write_text(json.dumps(got))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def one(case: str, scen: Path, args: argparse.Namespace, tmp: Path, i: int) -> dict[str, Any]:
    extra: tuple[str, ...] = ("--set", "run.viz_rate=0") if case == "off" else ()
    kid = None
    if case == "live":
        port = free_port()
        extra = ("--foxglove", f"127.0.0.1:{port}")
        kid = subprocess.Popen([sys.executable, __file__, "--client", f"ws://127.0.0.1:{port}",
                                str(tmp / f"client{i}.json")])
    try:
        r = realtime.rig_run(scen, args.seconds, args.warmup, 0.001, 50,
                             tmp / f"{case}{i}.mcap", extra)
    finally:
        if kid is not None:
            kid.send_signal(signal.SIGTERM)
            kid.wait(10)
    if kid is not None:
        r["client"] = json.loads((tmp / f"client{i}.json").read_text())
    return r


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=3, help="rounds of the three cases (default 3)")
    p.add_argument("--seconds", type=float, default=20.0, help="steady-state window, s")
    p.add_argument("--warmup", type=float, default=2.0, help="s before the window opens")
    p.add_argument("--client", nargs=2, metavar=("URL", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.client:
        client(*args.client)
        return 0
    rows: list[dict[str, dict[str, Any]]] = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        scen = realtime.base_scenario(tmp)
        for i in range(args.runs):
            row = {}
            for case in CASES:
                t0 = time.monotonic()
                row[case] = r = one(case, scen, args, tmp, i)
                per = ", ".join(f"{k} {v:.2f}" for k, v in r["per_process"].items())
                cl = r.get("client")
                print(f"round {i} {case:4s}: {r['cores_total']:.2f} cores ({per}); at 1 sample "
                      f"{100 * r['at_one']:.1f}%, p99 {r['p99']:.0f}"
                      + (f"; client got {cl['messages']} messages, {cl['bytes'] / 1e6:.1f} MB"
                         f" on {cl['channels']} channels" if cl else "")
                      + ("  ** ENDED EARLY: " + " | ".join(r["tail"]) + " **"
                         if r["ended_early"] else "")
                      + f"  ({time.monotonic() - t0:.0f} s)", flush=True)
            rows.append(row)
    print(f"\nmedian of {len(rows)} round(s), {args.seconds:g} s windows, demo base case, 1 kHz:")
    print(f"  {'case':6s} {'cores':>7s} {'recorder':>9s} {'x off':>7s} {'at 1 sample':>12s}")
    for case in CASES:
        def med(fn: Any, case: str = case) -> float:
            return statistics.median(fn(r[case], r) for r in rows)
        print(f"  {case:6s} {med(lambda c, r: c['cores_total']):7.3f} "
              f"{med(lambda c, r: c['per_process']['recorder']):9.3f} "
              f"{med(lambda c, r: c['cores_total'] / r['off']['cores_total']):7.3f} "
              f"{100 * med(lambda c, r: c['at_one']):11.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
