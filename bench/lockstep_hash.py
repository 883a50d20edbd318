"""Fingerprint what lockstep runs of the paper's rows record, to show a change kept them.

A lockstep run is deterministic from its seed, so a change to the rig that must not
change behaviour (a faster loop, a refactor) must record the same values. This runs
every variant of the rows given (default: all 17; bisections left out: they are more
runs of the same loops), and writes, per run and topic, the sha256 of the messages with
their wall-clock stamps left out (every field ending in ``_ns``; not hashed: the nodes'
Stats, which hold wall-clock figures, the run's start/stop, and the recorder's Foxglove
view, drawn from whichever sample is newest when a state arrives), plus the
trajectories (q, dq, tau) for a comparison by value. ``--compare A B`` says which topics
are bit for bit the same and, where not, the largest difference in q, dq and tau.

    .venv/bin/python bench/lockstep_hash.py --out runs/hash-new.json [ROW ...]
    .venv/bin/python bench/lockstep_hash.py --compare runs/hash-old.json runs/hash-new.json
    .venv/bin/python bench/lockstep_hash.py --transport inproc --out runs/hash-inproc.json

The CAN frames' topic (``can/<bus>``) and their ``channel`` field name the bus that carried
them: they are fingerprinted as ``can``, without it (a run on vcan, on the loopback hub or
on the inproc transport records the same frames).

``--set SECTION.KEY=VALUE`` is handed to each run (``--set run.duration=0.5``: short runs,
to be compared only with fingerprints made with the same overrides).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
# wall-clock figures (Stats), the orchestrator's start/stop, and what the recorder derives
# for Foxglove from the newest sample when a state comes in (which one that is depends on
# arrival order, not on the loop)
SKIP = ("/stats", "/control")
SKIP_PART = "/viz/"
TRAJECTORIES = {"plant/state": ("q", "dq"), "controller/command": ("tau",)}


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not k.endswith("_ns")}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def fingerprint(path: Path) -> dict[str, Any]:
    """Per topic: the hash of its stamp-free messages, their count, and trajectories."""
    from mcap.reader import make_reader

    hashes: dict[str, Any] = {}
    traj: dict[str, list[list[float]]] = {}
    dec = msgspec.json.Decoder()
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            topic = channel.topic
            if channel.message_encoding != "json" or any(topic.endswith(s) for s in SKIP) \
                    or SKIP_PART in topic:
                continue
            try:
                msg = dec.decode(message.data)
            except msgspec.DecodeError:
                msg = json.loads(message.data)
            if topic.startswith("can/"):  # the bus's name is not a value of the run
                topic = "can"
                msg.pop("channel", None)
            h = hashes.setdefault(topic, [hashlib.sha256(), 0])
            h[0].update(json.dumps(_strip(msg), sort_keys=True).encode())
            h[1] += 1
            for name, fields in TRAJECTORIES.items():
                if topic.endswith(name):
                    for fld in fields:
                        traj.setdefault(f"{name}.{fld}", []).append(msg[fld])
    return {"topics": {t: {"sha256": h.hexdigest(), "n": n} for t, (h, n) in hashes.items()},
            "trajectories": traj}


def run_rows(rows: list[str], out: Path, sets: tuple[str, ...] = (),
             transport: str = "zenoh") -> None:
    from forcerig.rig.judging.rows import paper_rows

    known = paper_rows()
    rows = rows or list(known)
    result: dict[str, Any] = {}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        for row in rows:
            log = Path(tmp) / f"{row}.mcap"
            p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run",
                                str(known[row].path), "--clock", "lockstep", "--no-progress",
                                "--transport", transport,
                                "--set", "bisect.key=", *(w for kv in sets for w in
                                                          ("--set", kv)),
                                "--out", str(log)], cwd=ROOT,
                               capture_output=True, text=True)
            # the row's log and its variants' (ROW.VARIANT.mcap), each once
            logs = sorted(set(Path(tmp).glob(f"{row}.*mcap")) | ({log} if log.exists()
                                                                  else set()))
            for lg in logs:
                result[lg.name] = fingerprint(lg)
            verdict = (p.stdout.strip().splitlines() or ["?"])[-1]
            print(f"{row}: {len(logs)} run(s), {verdict} ({time.monotonic() - t0:.0f} s)",
                  flush=True)
    out.write_text(json.dumps(result))
    print(f"fingerprints: {out}")


def compare(a_path: Path, b_path: Path) -> int:
    a, b = json.loads(a_path.read_text()), json.loads(b_path.read_text())
    same = differ = 0
    for run in sorted(set(a) | set(b)):
        if run not in a or run not in b:
            print(f"{run}: only in {'the first' if run in a else 'the second'}")
            differ += 1
            continue
        ta, tb = a[run]["topics"], b[run]["topics"]
        bad = sorted(t for t in set(ta) | set(tb) if ta.get(t) != tb.get(t))
        if not bad:
            same += 1
            print(f"{run}: every topic the same ({len(ta)} topics)")
            continue
        differ += 1
        diffs = []
        for k, va in a[run]["trajectories"].items():
            vb = b[run]["trajectories"].get(k)
            if vb is None or len(vb) != len(va):
                diffs.append(f"{k}: {len(va)} vs {len(vb or [])} samples")
                continue
            diffs.append(f"{k} max |diff| {np.max(np.abs(np.asarray(va) - np.asarray(vb))):.2e}")
        print(f"{run}: {len(bad)} of {len(ta)} topics differ ({', '.join(bad[:4])}"
              f"{'...' if len(bad) > 4 else ''}); {'; '.join(diffs)}")
    print(f"\n{same} run(s) the same bit for bit, {differ} not")
    return 0 if differ == 0 else 1


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rows", nargs="*", help="rows to run (default: all of the paper's)")
    p.add_argument("--out", default="runs/lockstep-hash.json", help="fingerprints file")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two files")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   dest="sets", help="passed to each forcerig run (repeatable), e.g. "
                   "run.duration=0.5 for short runs (compare only files made alike)")
    p.add_argument("--transport", choices=("zenoh", "inproc"), default="zenoh",
                   help="what carries the runs' messages (default zenoh: the rig); the "
                   "fingerprints of both, compared, show the inproc transport records what "
                   "the rig records")
    args = p.parse_args()
    if args.compare:
        return compare(Path(args.compare[0]), Path(args.compare[1]))
    run_rows(args.rows, Path(args.out), tuple(args.sets), args.transport)
    return 0


if __name__ == "__main__":
    sys.exit(main())
