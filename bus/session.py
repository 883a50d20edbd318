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
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Sequence

import zenoh

from forcerig.errors import BusError, ConfigError

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]", "::1")


def check_endpoint(endpoint: str, *, allow_remote: bool = False) -> str:
    """Validate a Zenoh endpoint ``tcp/HOST:PORT``; remote hosts need ``allow_remote``."""
    if not endpoint.startswith(("tcp/", "udp/")) or ":" not in endpoint:
        raise ConfigError(
            f"bad Zenoh endpoint {endpoint!r}; allowed: tcp/HOST:PORT", key="connect"
        )
    host = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
    if not allow_remote and host not in LOOPBACK_HOSTS and not host.startswith("127."):
        raise ConfigError(
            f"endpoint {endpoint!r} is not on loopback; pass --allow-remote to join a rig "
            "on another host",
            key="connect",
        )
    return endpoint


def zenoh_config(
    mode: str = "client",
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and (by default) no multicast scouting."""
    if mode not in ("client", "peer", "router"):
        raise ConfigError(f"bad Zenoh mode {mode!r}; allowed: client, peer, router")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    # gossip is unicast over established sessions: it is how peers learn each other
    cfg.insert_json5("scouting/gossip/enabled", json.dumps(mode != "client"))
    # shared memory loses messages under a stalled receiver (the module's doc)
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return cfg


#: Where a peer listens for its peers' direct connections (any free port, loopback only).
PEER_LISTEN = "tcp/127.0.0.1:0"


def open_session(connect: str, *, mode: str = "peer", listen: str = PEER_LISTEN
                 ) -> zenoh.Session:
    """Open a session to the rig's router at ``connect`` (``tcp/HOST:PORT``).

    ``mode="peer"`` (default) also listens on ``listen`` so that the other processes
    connect directly; ``mode="client"`` sends everything through the router.
    """
    try:
        return zenoh.open(zenoh_config(mode, connect=[connect],
                                       listen=[listen] if mode == "peer" else []))
    except zenoh.ZError as exc:
        raise BusError(f"cannot open a Zenoh session to {connect}: {exc}") from exc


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


def start_router(host: str = "127.0.0.1", port: int = 0) -> tuple[zenoh.Session, str]:
    """Start an in-process Zenoh router listening on ``tcp/host:port`` (0 = a free port).

    Returns the session and the endpoint the nodes connect to.
    """
    last: Exception | None = None
    for _ in range(5):
        p = port or free_port(host)
        endpoint = f"tcp/{host}:{p}"
        try:
            return zenoh.open(zenoh_config("router", listen=[endpoint])), endpoint
        except zenoh.ZError as exc:  # port taken between free_port() and listen
            last = exc
            if port:
                break
    raise BusError(f"cannot start a Zenoh router on {host}:{port or 'a free port'}: {last}")
