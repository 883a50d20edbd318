"""Soak: a long realtime run in contact, watched for growth, loss and recorder lag.

Runs the demo scenario's base case (direct force feedback K_F = 0.5 pressing on the
table, realtime) for ``--minutes`` and, every ``--every`` seconds, reads the resident
memory (VmRSS) of every process of the rig from /proc. At the end it reads the log and
prints:

- RSS per process at the first sample after the warm-up and at the last, and the growth
  (the target: < 10% for every process);
- messages lost per channel: the sequence gaps of every Zenoh topic, and the CAN frames
  the sensor says it sent that are not in the log (the target: 0 everywhere);
- the recorder's lag on CAN (the time from the sensor's sample to the recorder reading
  its frames off the bus): p50, p99, max (the target: p99 < 50 ms).

Everything it starts is its own child and is stopped by PID.

    .venv/bin/python bench/soak.py [--minutes 10] [--every 10] [--out runs/soak.mcap]
    .venv/bin/python bench/soak.py --log runs/soak.mcap   # the log figures again, no run
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realtime import ROOT, _children, _role, base_scenario


def _rss(root: int) -> dict[str, float]:
    """MB resident of every process of the tree under ``root``, by role."""
    out: dict[str, float] = {}
    for p in _children(root):
        try:
            cmd = open(f"/proc/{p}/cmdline").read().replace("\0", " ")
            status = open(f"/proc/{p}/status").read()
        except OSError:
            continue
        kb = next((int(ln.split()[1]) for ln in status.splitlines()
                   if ln.startswith("VmRSS:")), 0)
        out[_role(cmd)] = out.get(_role(cmd), 0.0) + kb / 1024
    return out


def _lag_ms(log: Any) -> np.ndarray:
    """ms from each sensor sample's send to the recorder reading its second frame."""
    import can

    from forcerig.sensor import protocol

    topic = next((t for t in log.topics if t.startswith("can/")), None)
    if topic is None:
        return np.zeros(0)
    asm = protocol.FrameAssembler()
    sent = {m["sample"]: m["send_ns"] for m in log.get("sensor/sample")}
    lags = []
    for fr in log.topics[topic]:
        r = asm.feed(can.Message(arbitration_id=fr["arbitration_id"], dlc=fr["dlc"],
                                 data=bytes(fr["data"]), is_extended_id=fr["is_extended_id"]),
                     fr["recv_ns"])
        if r is not None and r.sample in sent:
            lags.append((fr["recv_ns"] - sent[r.sample]) / 1e6)
    return np.asarray(lags)


def _run(args: argparse.Namespace, out: Path) -> tuple[int, str, list[Any]]:
    """The soak run itself: its exit code, its last line, the RSS samples."""
    seconds = args.minutes * 60
    samples: list[tuple[float, dict[str, float]]] = []
    with tempfile.TemporaryDirectory() as tmp:
        scen = base_scenario(Path(tmp))
        cmd = [sys.executable, "-m", "forcerig.rig.cli", "run", str(scen), "--clock",
               "realtime", "--set", f"run.duration={seconds}", "--out", str(out),
               "--no-progress"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, cwd=ROOT)
        assert proc.stdout is not None
        try:
            for line in proc.stdout:
                if "all nodes ready" in line:
                    break
            t0 = time.monotonic()
            time.sleep(args.warmup)
            while proc.poll() is None and time.monotonic() - t0 < seconds:
                samples.append((time.monotonic() - t0, _rss(proc.pid)))
                print(f"[soak] {samples[-1][0]:6.0f} s  RSS MB "
                      + ", ".join(f"{k} {v:.0f}" for k, v in sorted(samples[-1][1].items())),
                      flush=True)
                time.sleep(args.every)
            print("[soak] the run is over; forcerig run analyses its log...", flush=True)
            tail = proc.stdout.read()
            proc.wait()
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(60)
    last = tail.strip().splitlines()[-1] if tail.strip() else ""
    return proc.returncode, last, samples


def _log_figures(out: Path) -> dict[str, Any]:
    """Loss per channel against the senders' counts, CAN included; the recorder's CAN lag."""
    from forcerig.rig.metrics.analysis import can_check, log_losses, read_log

    print(f"[soak] reading {out} ...", flush=True)
    log = read_log(out)
    lost = log_losses(log)
    cc = can_check(log)
    lag = _lag_ms(log)
    return {"lost": {t: v.lost for t, v in lost.items()},
            "sent": {t: v.sent for t, v in lost.items()},
            "can_missing_from_log": cc.missing_from_log,
            "can_sent": cc.sensor_frames_sent,
            "recorder_missing": json.loads(log.metadata.get("recorder", {}).get("missing",
                                                                                 "{}")),
            "recorder_can_lag_ms": {"p50": float(np.median(lag)), "p99": float(
                np.percentile(lag, 99)), "max": float(lag.max())} if lag.size else {}}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0, help="length of the run")
    p.add_argument("--every", type=float, default=10.0, help="s between RSS samples")
    p.add_argument("--warmup", type=float, default=20.0, help="s before the first RSS sample")
    p.add_argument("--out", default="runs/soak.mcap", help="the run's log")
    p.add_argument("--json", help="write every figure to this JSON file")
    p.add_argument("--log", help="no run: the log figures of an earlier soak's log")
    args = p.parse_args()
    res: dict[str, Any] = {"minutes": args.minutes}
    if args.log:
        out = Path(args.log).resolve()
    else:
        out = Path(args.out).resolve()
        code, last, samples = _run(args, out)
        if not samples:
            print(f"soak: the run ended before its first RSS sample (exit {code}): {last}")
            return 1
        first, final = samples[0][1], samples[-1][1]
        growth = {k: (final.get(k, 0.0) - v) / v for k, v in first.items() if v > 0}
        res |= {"exit": code, "said": last, "rss_first_mb": first, "rss_last_mb": final,
                "rss_growth": growth, "rss_span_s": samples[-1][0] - samples[0][0]}
        print(f"soak: {args.minutes:g} min realtime, exit {code} ({last})")
        for k in sorted(first):
            print(f"  RSS {k:10s} {first[k]:7.1f} -> {final.get(k, 0.0):7.1f} MB "
                  f"({100 * growth.get(k, 0.0):+.1f}%) over {res['rss_span_s']:.0f} s",
                  flush=True)
        if args.json:  # what the run gave, before the (long) reading of its log
            Path(args.json).write_text(json.dumps(res, indent=1))
    res |= _log_figures(out)
    lost = res["lost"]
    print("  lost per channel (against the senders' counts): "
          + (", ".join(f"{t}: {n}" for t, n in lost.items() if n) or "none")
          + f"; CAN frames missing from the log: {res['can_missing_from_log']} of "
          f"{res['can_sent']}; the recorder's own count of what never reached it: "
          f"{res['recorder_missing'] or 'none'}")
    if res["recorder_can_lag_ms"]:
        r = res["recorder_can_lag_ms"]
        print(f"  recorder lag on CAN: p50 {r['p50']:.1f} ms, p99 {r['p99']:.1f} ms, "
              f"max {r['max']:.1f} ms")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
