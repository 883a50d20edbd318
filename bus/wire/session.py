"""Zenoh session set-up: loopback endpoints, multicast scouting off, peer links.

Every session of the rig is opened here so that no process ever scouts the LAN by
multicast (``scouting/multicast/enabled = false``) and every endpoint is explicit.

Topology: the rig's router is only the rendezvous. Each process opens a *peer* session
that connects to the router and listens on a port of its own on loopback; the router
tells the peers about each other by gossip (unicast, over the connections it already
has) and they connect directly, so each message crosses one hop, not two. Measured at
1 kHz with the rig's message pattern (``bench/floor.py``, 2 cores): ~1.2-1.3 cores for
bare peers against ~1.6 when every hop goes through the router, whose own share drops
from ~0.4-0.6 core to ~0.02.
Where two peers cannot reach each other directly, the router still relays for them.

Shared memory is off (``transport/shared_memory/enabled = false``). Zenoh 1.x puts any
payload over 3 KB (the nodes' log batches) into a 16 MB shared-memory pool on its own and
sends only a reference. When a receiver stalls (SIGSTOP, or the kernel's realtime
throttling) the sender's pool wraps around and reuses buffers the stalled receiver still
holds, and that receiver then reads *later* messages in place of the ones it was sent
(message n + 838 for n, with 20 KB payloads: 838 = 16 MB / 20 KB). The recorder got the
same batch twice and never the ones in between (920 plant states of one realtime run, a
controller batch of the 10-min soak), with no error anywhere. Over TCP a stalled receiver
instead slows its senders down (reliable, BLOCK), and nothing is lost.
``tests/test_zenoh_stall.py`` holds it, and ``tests/zenoh_stall.py --shm`` shows the
fault itself.

A router that connects to nothing opens at once (``scouting/delay = 0``): Zenoh's default
waits 500 ms in ``zenoh.open`` for scouted peers to come, and with multicast off none can,
so every run (each point of a sweep, each probe of a bisection) paid half a second before
its nodes could be started (measured: router open 0.50 s against 0.002 s).
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from forcerig.bus.wire import schema
from forcerig.errors import BusError, ConfigError

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]", "::1")


def is_loopback(host: str) -> bool:
    """``host`` (of an endpoint) is this machine's loopback: 127.0.0.0/8, ::1, localhost."""
    return host in LOOPBACK_HOSTS or host.startswith("127.")


def endpoint_host_port(endpoint: str, flag: str = "option.connect") -> tuple[str, int]:
    """The host and port of ``tcp/HOST:PORT`` (or ``udp/``); ConfigError naming ``flag``."""
    if not endpoint.startswith(("tcp/", "udp/")) or ":" not in endpoint:
        raise ConfigError(f"{flag} {endpoint!r}: not a Zenoh endpoint; allowed: "
                          "tcp/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{flag} {endpoint!r}: not a Zenoh endpoint; allowed: "
                          "tcp/HOST:PORT with PORT 0..65535, e.g. tcp/127.0.0.1:7447")
    return host, int(port)


def check_endpoint(endpoint: str, *, allow_remote: bool = False, flag: str = "option.connect"
                   ) -> str:
    """Validate a Zenoh endpoint ``tcp/HOST:PORT``; remote hosts need ``allow_remote``.

    The rig's traffic stays on loopback unless someone asks otherwise on purpose: a router
    or rig on another host is refused without ``--allow-remote``, and the refusal names
    the option (``flag``) and the value that were given.
    """
    host, _ = endpoint_host_port(endpoint, flag)
    if not allow_remote and not is_loopback(host):
        raise ConfigError(f"{flag} {endpoint}: not on loopback; pass option.allow_remote to "
                          "use a router or rig on another host")
    return endpoint


def zenoh_settings(
    mode: str = "client",
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
) -> dict[str, Any]:
    """The rig's Zenoh settings, config path -> value: explicit endpoints and (by default)
    no multicast scouting. :func:`zenoh_config` builds a session's config from them, and
    ``forcerig schema`` exports them for a node written without this package."""
    if mode not in ("client", "peer", "router"):
        raise ConfigError(f"bad Zenoh mode {mode!r}; allowed: client, peer, router")
    out: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": bool(multicast_scouting),
        # gossip is unicast over established sessions: it is how peers learn each other
        "scouting/gossip/enabled": mode != "client",
        # shared memory loses messages under a stalled receiver (the module's doc)
        "transport/shared_memory/enabled": False,
        "connect/endpoints": list(connect),
        "listen/endpoints": list(listen),
    }
    if mode == "router" and not connect and not multicast_scouting:
        out["scouting/delay"] = 0  # nothing to scout for (module doc)
    return out


def zenoh_config(
    mode: str = "client",
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and (by default) no multicast scouting."""
    cfg = zenoh.Config()
    for path, value in zenoh_settings(mode, connect=connect, listen=listen,
                                      multicast_scouting=multicast_scouting).items():
        cfg.insert_json5(path, json.dumps(value))
    return cfg


#: Where a peer listens for its peers' direct connections (any free port, loopback only).
PEER_LISTEN = "tcp/127.0.0.1:0"


def local_address_towards(host: str, port: int) -> str:
    """This host's address on the interface that leads to ``host`` (the kernel's route).

    No packet is sent: connecting a UDP socket only picks the route and its source.
    """
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as s:
        s.connect((host.strip("[]"), port or 9))
        return str(s.getsockname()[0])


def peer_listen_for(connect: str) -> str:
    """Where a peer of the rig at ``connect`` listens for its peers' direct links.

    On loopback, loopback (``PEER_LISTEN``); with a router on another host (the plant on
    a simulation host, ``--hosts netns``), the address of the interface that reaches the
    router, so that the peers there can reach this one directly too, and nothing listens
    on any other interface.
    """
    host, port = endpoint_host_port(connect)
    if is_loopback(host):
        return PEER_LISTEN
    try:
        addr = local_address_towards(host, port)
    except OSError as exc:
        raise BusError(f"cannot open a Zenoh session to {connect}: no route to {host} "
                       f"({exc})") from exc
    return f"tcp/[{addr}]:0" if ":" in addr else f"tcp/{addr}:0"


def open_session(connect: str, *, mode: str = "peer", listen: str = "",
                 stamp_arrivals: bool = False) -> zenoh.Session:
    """Open a session to the rig's router at ``connect`` (``tcp/HOST:PORT``).

    ``mode="peer"`` (default) also listens on ``listen`` (by default
    ``peer_listen_for(connect)``) so that the other processes connect directly;
    ``mode="client"`` sends everything through the router. ``stamp_arrivals``: Zenoh's
    timestamping on, so that a sample that comes without a timestamp (the rig's other
    sessions send none) is stamped by this session's clock as it arrives, in Zenoh's own
    thread (``bus.runtime.node.Inbox(stamped=True)`` reads it); this session's own puts are then
    stamped too, which its receivers ignore.
    """
    if mode == "peer" and not listen:
        listen = peer_listen_for(connect)
    try:
        cfg = zenoh_config(mode, connect=[connect], listen=[listen] if mode == "peer" else [])
        if stamp_arrivals:
            cfg.insert_json5("timestamping/enabled", "true")
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        why = str(exc).split(" at /", 1)[0].rstrip()  # not the Rust source's path
        raise BusError(f"cannot open a Zenoh session to {connect}: {why}") from exc


def wait_peers(session: zenoh.Session, n: int, timeout: float) -> int:
    """Wait until ``session`` has direct links to at least ``n`` peers; returns how many.

    Messages sent before a direct link is up go through the router, which is correct but
    costs a hop: a node waits for its links before it says it is ready.
    """

    deadline = time.monotonic() + timeout
    while True:
        have = sum(1 for _ in session.info.peers_zid())
        if have >= n or time.monotonic() >= deadline:
            return have
        time.sleep(0.01)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def start_router(host: str = "127.0.0.1", port: int = 0, listen: Sequence[str] = ()
                 ) -> tuple[zenoh.Session, str]:
    """Start an in-process Zenoh router listening on ``tcp/host:port`` (0 = a free port).

    ``listen`` are more endpoints it listens on, given on purpose (``--listen``: another
    interface, or another loopback address); the rig's own processes use the first.
    Returns the session and the endpoint the nodes connect to.
    """
    last: Exception | None = None
    for _ in range(5):
        p = port or free_port(host)
        endpoint = f"tcp/{host}:{p}"
        try:
            return zenoh.open(zenoh_config("router", listen=[endpoint, *listen])), endpoint
        except zenoh.ZError as exc:  # port taken between free_port() and listen
            last = exc
            if port or listen:
                break
    also = f" and {', '.join(listen)}" if listen else ""
    raise BusError(f"cannot start a Zenoh router on {host}:{port or 'a free port'}{also}: "
                   f"{last}")


def wait_router(session: zenoh.Session, timeout: float) -> bool:
    """Wait until ``session`` is linked to a Zenoh router (True), or ``timeout`` s (False).

    A peer session opens even when nothing answers at the endpoint it connects to (it
    keeps trying in the background), so a rig told to use an existing router checks
    that one is there before it starts anything.
    """
    deadline = time.monotonic() + timeout
    while not any(True for _ in session.info.routers_zid()):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


#: The Zenoh encoding of every message of ``bus.wire.schema`` (compact UTF-8 JSON).
JSON = zenoh.Encoding.APPLICATION_JSON
#: The encoding of a log batch (``bus.wire.schema.pack_log``): binary, with the packing named.
LOG_BATCH = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("forcerig.LogBatch")


def encoding_for(topic: str) -> zenoh.Encoding:
    """The Zenoh encoding of what is published on ``topic`` (under the rig's prefix): a log
    batch (``log/<node>``) or JSON (everything else).

    Set once on the declared publisher (``declare_publisher(encoding=...)``), never per
    put: passed to every put it cost the caller +0.4-0.7 us of CPU a put, on the
    publisher nothing measurable (bench/encoding.py; a put costs the caller ~1.2 us with
    no subscriber, ~12 us with one).
    """
    return LOG_BATCH if topic.split("/", 1)[0] == schema.LOG else JSON
