"""A live view of a running rig: the Foxglove WebSocket protocol, fed by the recorder.

``forcerig run|demo ... --foxglove [HOST:PORT]`` starts a :class:`LiveServer` in the
orchestrator; the recorder hands it every record it writes (the rig's channels, the CAN
frames and Foxglove's view, ``rig.viz``), with the same schema and ``log_time``, so a
live run looks in Foxglove as its log does after. The server is foxglove-sdk's: its
WebSocket server runs on the SDK's own (Rust) threads, so serving a client costs the
recorder only the hand-over of each record (``channel.log``, ~2 us); with no client
connected the SDK drops the record at once.
"""

from __future__ import annotations

import ipaddress
from typing import Final

import foxglove

from forcerig.bus.wire.session import is_loopback
from forcerig.errors import ConfigError, RigError
from forcerig.rig.recording.viz import Channel

DEFAULT: Final = "127.0.0.1:8765"


def parse_address(text: str, allow_remote: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) of the live server; ConfigError names the
    flag, the value and what is allowed. A non-loopback host only with ``allow_remote``."""
    host, sep, port_s = text.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_s)
        if not sep or not 0 <= port <= 65535:
            raise ValueError
        ipaddress.ip_address(host)  # an address: the server binds it as given
    except ValueError:
        raise ConfigError(f"option.foxglove {text!r}: allowed HOST:PORT with an IP address and a "
                          f"port 0..65535, e.g. {DEFAULT}") from None
    if not is_loopback(host) and not allow_remote:
        raise ConfigError(f"option.foxglove {text!r}: {host} is not a loopback address; the live "
                          "server listens on loopback unless option.listen exposes the rig")
    return host, port


class LiveServer:
    """Foxglove's WebSocket server with one channel per recorded topic, made on first use."""

    def __init__(self, host: str, port: int, name: str = "forcerig") -> None:
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._ctx)
        except Exception as exc:  # the SDK raises its own error types (a port in use...)
            raise RigError(f"the Foxglove live server could not listen on {host}:{port}: "
                           f"{exc}") from exc
        self.host, self.port = host, self._server.port
        self._channels: dict[str, foxglove.Channel] = {}

    @property
    def address(self) -> str:
        """Where a Foxglove client connects: ``ws://HOST:PORT``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def __call__(self, topic: str, desc: Channel, data: bytes, log_time: int) -> None:
        """Serve one record (the recorder's live sink; called under its lock)."""
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = foxglove.Channel(
                topic, message_encoding=desc.message_encoding,
                schema=foxglove.Schema(name=desc.schema_name, encoding=desc.schema_encoding,
                                       data=desc.schema_data), context=self._ctx)
        ch.log(data, log_time=log_time)

    def stop(self) -> None:
        """Close the channels and stop the server (its clients are disconnected)."""
        for ch in self._channels.values():
            ch.close()
        self._server.stop()
