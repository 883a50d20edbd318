"""The kernel's netem against the rig's impairment model (``bus.links.impair``), without the rig.

A bare Zenoh ping-pong -- two processes with the rig's session settings
(``bus.wire.session.zenoh_config``: peer mode, explicit endpoints, no multicast scouting), no
DART -- across two network namespaces (the ``plant`` and ``controller`` hosts of
``--hosts netns``, ``rig.launch.hosts.Hosts``), at a rate software emulation holds. The
controller's host pings, the plant's echoes. It runs under four kinds of link:

- **baseline**: nothing on the link (what the transport and the machine cost);
- **netem**: the kernel's netem on the plant's link, both ways, as ``--netem plant.FIELD``
  puts it (``Hosts.netem``);
- **model**: a clean link, and the rig's own model on both ends, as ``--link`` applies it
  to a received message (``bus.links.linkrx.DueLine``: an ``Impairer``, each copy due at its
  arrival plus its delay and taken on the receiver's own thread when due), with the same
  parameters: the ping link impaired at the echo, the pong link at the pinger.

For each setting (pure delay, delay + jitter, delay + loss) it prints the quantiles of the
round trip beyond the baseline's median, for netem and for the model, how many pings came
back, and the two-sample Kolmogorov-Smirnov distance between the two (scipy's
``ks_2samp``), and draws their distributions (``OUT/netem-tier.png``); the figures go to
``OUT/netem-tier.json``. What to expect where they differ: netem delays TCP segments (Zenoh
runs on TCP here) and TCP sends a lost segment again, so a netem "loss" arrives late, by a
retransmission timeout (>= 200 ms on Linux); the model drops whole messages, so a model
loss never arrives. And TCP delivers in order: a segment that netem's jitter put behind a
later one holds that one back, where the model reorders whole messages.

Needs root, network namespaces and a kernel with netem (``sch_netem``). ``./dev netem-tier``
runs it here where the kernel has netem, else in the vcan tier's microVM::

    ./dev netem-tier                        # what CI and the README's figures run
    .venv/bin/python bench/netem_tier.py [--count 400] [--rate 20] [--delay 20ms]
        [--jitter 5ms] [--loss 5%] [--out runs/netem-tier]

Exit 0 when every condition ran (the figures are what they are: a finding either way), 1
when one failed, 2 on bad options, 3 when this machine cannot run it (no root, no netns, no
netem), with what is missing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

PING, PONG = "forcerig/netem-tier/ping", "forcerig/netem-tier/pong"
FRAME = struct.Struct("<qq")  # the ping's number (-1: a warm-up, never impaired), sent at ns
PORT = 7447  # the echo's port on the plant host (a namespace of its own: nothing else there)
QUANTILES = (5, 25, 50, 75, 95, 99)
START_TIMEOUT_S = 120.0  # the emulated microVM imports Zenoh slowly
DRAIN_S = 3.0  # after the last ping: a retransmitted segment's timeout is >= 200 ms, doubling


def _impairer(spec: str, seed: int, link: str) -> Any:
    """The rig's model of one link from ``--impair`` (JSON of LinkImpairment's fields)."""
    from forcerig.bus.links.impair import Impairer, LinkImpairment

    return Impairer(LinkImpairment(**json.loads(spec)), seed, link) if spec else None


def _stop_event() -> threading.Event:
    """Set by SIGTERM or SIGINT: the role closes its session and ends."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


class _Receiver:
    """A receiving end as a rig node's is: Zenoh's thread stamps each sample's arrival and
    queues it, and one loop (:meth:`run`) takes them, passes the impaired ones through the
    model's ``DueLine`` and hands each on (``deliver(payload, ns)``, ns when it was taken)
    once due, sleeping until the next is due or a sample arrives."""

    def __init__(self, link: str, impairer: Any, counters: Counter[str]) -> None:
        from forcerig.bus.links.linkrx import DueLine
        from forcerig.bus.timing.sched import set_timer_slack

        set_timer_slack()  # as the rig's nodes: a sleep to a due time ends at it
        self.queue: list[tuple[bytes, int]] = []
        self.lock = threading.Lock()
        self.ready = threading.Event()
        self.line = DueLine(link, impairer, counters) if impairer is not None else None

    def arrived(self, sample: Any) -> None:
        with self.lock:
            self.queue.append((sample.payload.to_bytes(), time.monotonic_ns()))
        self.ready.set()

    def run(self, stop: threading.Event, deliver: Any, warm: Any) -> None:
        while not stop.is_set():
            with self.lock:
                got, self.queue = self.queue, []
            for payload, ns in got:
                index, _ = FRAME.unpack_from(payload)
                if index < 0:
                    warm(payload)  # a warm-up: never impaired
                elif self.line is None:
                    deliver(payload, ns)
                else:
                    self.line.offer(index, payload, ns)
            wait = 0.1
            if self.line is not None:
                for payload, _due in self.line.due(time.monotonic_ns()):
                    deliver(payload, time.monotonic_ns())
                nxt = self.line.next_due_ns
                if nxt is not None:
                    wait = max(0.0, min(wait, (nxt - time.monotonic_ns()) / 1e9))
            if wait > 0:
                self.ready.wait(wait)
            self.ready.clear()
        if self.line is not None:
            self.line.close()


def echo(listen: str, impair: str, seed: int) -> int:
    """The plant's end: every ping back as a pong, after the model's ping link if any."""
    import zenoh

    from forcerig.bus.wire.session import zenoh_config

    stop = _stop_event()
    counters: Counter[str] = Counter()
    with zenoh.open(zenoh_config("peer", listen=[listen])) as session:
        pub = session.declare_publisher(PONG)
        rx = _Receiver("command", _impairer(impair, seed, "command"), counters)
        session.declare_subscriber(PING, rx.arrived)
        print("READY", flush=True)
        rx.run(stop, lambda payload, _ns: pub.put(payload), pub.put)
    return 0


def ping(connect: str, impair: str, seed: int, count: int, rate: float, out: Path) -> int:
    """The controller's end: ``count`` pings at ``rate`` Hz, each one's round trip."""
    import zenoh

    from forcerig.bus.wire.session import zenoh_config

    stop = _stop_event()
    counters: Counter[str] = Counter()
    rtt: dict[int, float] = {}
    warm = threading.Event()

    def arrived(payload: bytes, recv_ns: int) -> None:
        index, sent_ns = FRAME.unpack_from(payload)
        rtt.setdefault(index, (recv_ns - sent_ns) / 1e6)  # ms; a copy again is not counted

    with zenoh.open(zenoh_config("peer", connect=[connect])) as session:
        rx = _Receiver("state", _impairer(impair, seed, "state"), counters)
        done = threading.Event()
        loop = threading.Thread(target=rx.run, args=(done, arrived, lambda _p: warm.set()),
                                daemon=True)
        loop.start()
        session.declare_subscriber(PONG, rx.arrived)
        pub = session.declare_publisher(PING)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not warm.is_set():  # until the echo answers (its session and subscriber up)
            if stop.is_set() or time.monotonic() > deadline:
                print(f"no answer from the echo at {connect}", file=sys.stderr)
                return 1
            pub.put(FRAME.pack(-1, time.monotonic_ns()))
            warm.wait(0.2)
        t0 = time.monotonic() + 0.5
        late = 0
        for i in range(count):
            wait = t0 + i / rate - time.monotonic()
            if wait > 0:
                stop.wait(wait)
            else:
                late += 1
            if stop.is_set():
                return 1
            pub.put(FRAME.pack(i, time.monotonic_ns()))
        stop.wait(DRAIN_S)
        done.set()
        rx.ready.set()
        loop.join(2.0)
    out.write_text(json.dumps({"rtt_ms": [rtt.get(i) for i in range(count)],
                               "sent_late": late, "model_lost": counters["state_lost"]}))
    return 0


# -- the tier: every condition, then the figures -------------------------------------
def settings(delay: float, jitter: float, loss: float) -> dict[str, dict[str, Any]]:
    """The three settings, by name: LinkImpairment's (and Netem's) fields."""
    return {"delay": {"delay": delay},
            "delay + jitter": {"delay": delay, "jitter": jitter, "jitter_dist": "normal"},
            "delay + loss": {"delay": delay, "loss": loss}}


def run_condition(kind: str, fields: dict[str, Any], args: argparse.Namespace,
                  out: Path, seed: int) -> dict[str, Any]:
    """One ping-pong on fresh hosts: ``kind`` baseline | netem | model."""
    from forcerig.rig.launch.hosts import Hosts, Netem

    impair = json.dumps(fields) if kind == "model" else ""
    me = [sys.executable, os.path.abspath(__file__)]
    with Hosts() as hosts, contextlib.ExitStack() as stack:
        if kind == "netem":
            hosts.netem("plant", Netem(**fields))
        endpoint = f"tcp/{hosts.address('plant')}:{PORT}"
        echo_p = subprocess.Popen(hosts.command("plant", [
            *me, "echo", "--listen", endpoint, "--impair", impair, "--seed", str(seed)]),
            stdout=subprocess.PIPE, text=True)

        def stop_echo() -> None:
            if echo_p.poll() is None:
                echo_p.send_signal(signal.SIGTERM)  # by its PID: ours
                try:
                    echo_p.wait(10)
                except subprocess.TimeoutExpired:
                    echo_p.kill()
                    echo_p.wait()

        stack.callback(stop_echo)
        assert echo_p.stdout is not None
        if echo_p.stdout.readline().strip() != "READY":
            raise RuntimeError(f"{kind}: the echo did not start")
        res = subprocess.run(hosts.command("controller", [
            *me, "ping", "--connect", endpoint, "--impair", impair, "--seed", str(seed),
            "--count", str(args.count), "--rate", str(args.rate), "--result", str(out)]),
            capture_output=True, text=True, timeout=START_TIMEOUT_S + args.count / args.rate
            + 60)
        if res.returncode != 0:
            raise RuntimeError(f"{kind}: the ping failed ({res.returncode}): "
                               f"{res.stderr.strip()[-400:]}")
    return json.loads(out.read_text())


def quantiles(x: list[float]) -> dict[str, float]:
    """p5 ... p99 of ``x`` (numpy's default interpolation), ms."""
    import numpy as np

    return {f"p{q}": float(np.percentile(x, q)) for q in QUANTILES} if x else {}


HELD_MS = 20.0
"""A ping counts as held back when its round trip is more than twice the delay plus this
beyond the baseline: past the baseline's own p99 under emulation (~12 ms)."""


def figures(runs: dict[str, dict[str, Any]], fields: dict[str, dict[str, Any]]
            ) -> dict[str, Any]:
    """The round trips beyond the baseline's median, their quantiles and KS distances."""
    import numpy as np
    from scipy.stats import ks_2samp

    base = [r for r in runs["baseline"]["rtt_ms"] if r is not None]
    b50 = float(np.median(base))
    out: dict[str, Any] = {"baseline": {"median_ms": b50, "delivered": len(base),
                                        "sent": len(runs["baseline"]["rtt_ms"]),
                                        **{k: v - b50 for k, v in quantiles(base).items()}}}
    for name, f in fields.items():
        row: dict[str, Any] = {"held_over_ms": 2e3 * f["delay"] + HELD_MS}
        for kind in ("netem", "model"):
            r = runs[f"{name} / {kind}"]
            x = [v - b50 for v in r["rtt_ms"] if v is not None]
            row[kind] = {"delivered": len(x), "sent": len(r["rtt_ms"]),
                         "held": sum(1 for v in x if v > row["held_over_ms"]),
                         "late_150ms": sum(1 for v in x if v > 150.0), **quantiles(x),
                         "excess_ms": x}
        ks = ks_2samp(row["netem"]["excess_ms"], row["model"]["excess_ms"])
        row["ks"] = {"distance": float(ks.statistic), "p": float(ks.pvalue)}
        out[name] = row
    return out


def spec(f: dict[str, Any]) -> str:
    """A setting in words: ``delay 20 ms, jitter 5 ms (normal), loss 5%``."""
    words = [f"delay {f['delay'] * 1e3:g} ms"]
    if f.get("jitter"):
        words.append(f"jitter {f['jitter'] * 1e3:g} ms ({f.get('jitter_dist', 'uniform')})")
    if f.get("loss"):
        words.append(f"loss {f['loss'] * 100:g}%")
    return ", ".join(words)


def table(fig: dict[str, Any], fields: dict[str, dict[str, Any]]) -> str:
    """The terminal's table (ms, the round trip beyond the baseline's median)."""
    b = fig["baseline"]
    lines = [f"baseline (nothing on the link): median round trip {b['median_ms']:.2f} ms, "
             f"{b['delivered']}/{b['sent']} back; p95 {b['p95']:+.2f}, p99 {b['p99']:+.2f} ms",
             "round trip beyond the baseline's median, ms (both ways impaired: expect twice "
             "the delay)",
             f"  held: later than twice the delay + {HELD_MS:g} ms; >150ms: as late as a TCP "
             "retransmission's timeout; KS: two-sample Kolmogorov-Smirnov distance (p-value)",
             f"  {'setting':36s} {'link':6s} {'back':>9s} " + " ".join(
                 f"{'p' + str(q):>7s}" for q in QUANTILES) + f" {'held':>5s} {'>150ms':>6s}  KS"]
    for name, f in fields.items():
        row = fig[name]
        for kind in ("netem", "model"):
            r = row[kind]
            ks = (f"{row['ks']['distance']:.3f} (p {row['ks']['p']:.2g})"
                  if kind == "netem" else "")
            lines.append(f"  {(spec(f) if kind == 'netem' else ''):36s} {kind:6s} "
                         f"{r['delivered']:>4d}/{r['sent']:<4d} " + " ".join(
                             f"{r.get('p' + str(q), math.nan):7.2f}" for q in QUANTILES)
                         + f" {r['held']:>5d} {r['late_150ms']:>6d}  {ks}")
    return "\n".join(lines)


def plot(fig: dict[str, Any], fields: dict[str, dict[str, Any]], path: Path) -> Path:
    """Each setting's two distributions (empirical CDFs, as shares of the pings sent: a
    lost ping never reaches 1) side by side, twice the delay marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    f, axs = plt.subplots(1, len(fields), figsize=(4.6 * len(fields), 3.9), squeeze=False)
    for ax, (name, setting) in zip(axs[0], fields.items(), strict=True):
        row = fig[name]
        top = 0.0
        for kind, color in (("netem", "C0"), ("model", "C3")):
            r = row[kind]
            x = np.sort(r["excess_ms"])
            top = max(top, float(x[-1]) if len(x) else 0.0)
            ax.step(x, np.arange(1, len(x) + 1) / r["sent"], where="post", color=color,
                    label=f"{kind}: {r['delivered']}/{r['sent']} back, {r['held']} held")
        ax.axvline(2e3 * setting["delay"], color="k", ls=":", lw=1, label="twice the delay")
        ax.set_title(f"{spec(setting)}\nKS distance {row['ks']['distance']:.3f}", fontsize=9)
        ax.set_xlabel("round trip beyond the baseline's median, ms")
        if top > 150:  # retransmissions: seconds beside milliseconds
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axs[0][0].set_ylabel("share of the pings sent")
    f.tight_layout()
    f.savefig(path, dpi=110)
    plt.close(f)
    return path


def check_possible() -> str:
    """'' where the tier can run here, else what is missing."""
    if os.geteuid() != 0:
        return "needs root (network namespaces, tc)"
    from forcerig.rig.launch.hosts import check_possible as hosts_possible

    try:
        hosts_possible()
    except Exception as e:  # what is missing, said
        return str(e)
    if Path("/sys/module/sch_netem").exists():
        return ""
    # a module not loaded yet (modprobe), or netem built into the kernel (no /sys/module
    # entry then): a netem qdisc on the loopback of a throwaway network namespace says
    for probe in (["modprobe", "sch_netem"],
                  ["unshare", "--net", "sh", "-c", "ip link set lo up && "
                   "tc qdisc add dev lo root netem delay 1ms"]):
        try:
            if subprocess.run(probe, capture_output=True, timeout=10).returncode == 0:
                return ""
        except (OSError, subprocess.TimeoutExpired):  # no modprobe (a container), no tc
            pass
    return "this kernel has no netem (sch_netem)"


def duration(text: str) -> float:
    from forcerig.bus.links.impair import parse_field

    return float(parse_field("delay", text, "option")["delay"])  # type: ignore[arg-type]


def probability(text: str) -> float:
    from forcerig.bus.links.impair import parse_field

    return float(parse_field("loss", text, "option")["loss"])  # type: ignore[arg-type]


def main(argv: list[str] | None = None) -> int:
    """``netem_tier.py [options]``: the tier; ``echo`` and ``ping``: its two processes."""
    ap = argparse.ArgumentParser(prog="bench/netem_tier.py", description=__doc__.split(
        "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="role")
    e = sub.add_parser("echo")
    e.add_argument("--listen", required=True)
    p = sub.add_parser("ping")
    p.add_argument("--connect", required=True)
    p.add_argument("--count", type=int, default=400)
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--result", type=Path, required=True)
    for sp in (e, p):
        sp.add_argument("--impair", default="", help="LinkImpairment's fields, as JSON")
        sp.add_argument("--seed", type=int, default=1)
    ap.add_argument("--count", type=int, default=400, help="pings a condition (default 400)")
    ap.add_argument("--rate", type=float, default=20.0, help="pings a second (default 20)")
    ap.add_argument("--delay", type=duration, default=0.02, help="the delay (default 20ms)")
    ap.add_argument("--jitter", type=duration, default=0.005,
                    help="the jitter's std (normal; default 5ms)")
    ap.add_argument("--loss", type=probability, default=0.05, help="the loss (default 5%%)")
    ap.add_argument("--seed", type=int, default=1, help="the model's seed")
    ap.add_argument("--out", type=Path, default=Path("runs/netem-tier"))
    ap.add_argument("--replot", action="store_true", help="no ping-pongs: the table, the "
                    "JSON and the figure again from the round trips a run left in --out")
    args = ap.parse_args(argv)
    if args.role == "echo":
        return echo(args.listen, args.impair, args.seed)
    if args.role == "ping":
        return ping(args.connect, args.impair, args.seed, args.count, args.rate, args.result)
    if args.count < 20 or not args.rate > 0:
        ap.error("--count must be >= 20 and --rate > 0")
    fields = settings(args.delay, args.jitter, args.loss)
    conditions = [("baseline", "baseline", {})] + [
        (f"{n} / {kind}", kind, fields[n]) for n in fields for kind in ("netem", "model")]
    runs: dict[str, dict[str, Any]] = {}
    t0 = time.monotonic()
    if args.replot:
        for k, (label, _, _) in enumerate(conditions, start=1):
            path = args.out / f"{k}.json"
            if not path.is_file():
                print(f"netem tier: --replot: no round trips at {path} (run the tier first)",
                      file=sys.stderr)
                return 2
            runs[label] = json.loads(path.read_text())
    else:
        why = check_possible()
        if why:
            print(f"netem tier: cannot run here: {why}", file=sys.stderr)
            return 3
        args.out.mkdir(parents=True, exist_ok=True)
        for k, (label, kind, f) in enumerate(conditions, start=1):
            print(f"[netem tier] {k}/{len(conditions)} {label}: {args.count} pings at "
                  f"{args.rate:g} Hz ...", flush=True)
            try:
                runs[label] = run_condition(kind, f, args, args.out / f"{k}.json", args.seed)
            except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
                print(f"[netem tier] FAILED: {exc}", file=sys.stderr)
                return 1
    fig = figures(runs, fields)
    print(table(fig, fields))
    png = plot(fig, fields, args.out / "netem-tier.png")
    (args.out / "netem-tier.json").write_text(json.dumps(
        {"count": len(runs["baseline"]["rtt_ms"]), "rate_hz": args.rate, "settings": fields,
         "figures": fig}, indent=1))
    done = "redrawn" if args.replot else f"in {time.monotonic() - t0:.0f} s"
    print(f"[netem tier] {len(conditions)} conditions {done}; "
          f"figures: {args.out / 'netem-tier.json'}, {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
