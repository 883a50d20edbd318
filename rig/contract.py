"""The rig's wire contract, for a node written without this package (``forcerig schema``).

Everything a program in any language needs to take a node's place in a run -- the keys,
who publishes and who reads each one, the JSON Schema of every message, the Zenoh
settings, the log batches' packing, the CAN sensor's DBC and the loopback CAN hub's
records, and the life of a node from its token to its Stats -- is gathered here from the
modules that define it (``bus.wire.schema``, ``bus.wire.session``, ``bus.can.canloop``,
``sensor/ft_sensor.dbc``), so the export cannot drift from what the rig does.
``tests/external_controller.py`` is a controller written from this export alone.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from forcerig.bus.can import canloop
from forcerig.bus.wire import schema
from forcerig.bus.wire.session import PEER_LISTEN, zenoh_settings
from forcerig.sensor import protocol

#: Where the export says the rig's router is when none is named (``forcerig run`` prints
#: the real one, and the port of a run of one's own).
EXAMPLE_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class Key:
    """One key of the rig under its prefix (``<node>`` is plant, sensor or controller)."""

    key: str
    payload: str  # a message type (its JSON Schema in the export) or a format named below
    publisher: str
    readers: str
    when: str


#: Every key a run uses. ``tests/test_contract.py`` holds it against bus.wire.schema.TOPICS.
KEYS: tuple[Key, ...] = (
    Key(schema.STATE.name, schema.STATE.type.TYPE, "plant", "controller",
        "every plant step k (k = 0, 1, ... n_steps), after the step; in lockstep the plant "
        "waits for the command answering state k - link.command.delay before stepping on"),
    Key(schema.TRUTH.name, schema.TRUTH.type.TYPE, "plant", "sensor", "every plant step"),
    Key(schema.COMMAND.name, schema.COMMAND.type.TYPE, "controller", "plant",
        "one per state answered: step = the state's step, tick = the newest step received "
        "(= step unless the state link delays), state_seq = the state's seq"),
    Key(schema.SAMPLE.name, schema.SAMPLE.type.TYPE, "sensor", "recorder",
        "every sensor sample, in the sensor's log batches only (the wrench itself goes on "
        "the CAN bus)"),
    Key("event/<node>", schema.Event.TYPE, "every node", "orchestrator, recorder",
        "when something happens: kind 'done' when the node's run ended normally, 'error' "
        "when it failed"),
    Key(schema.STATS.name, schema.STATS.type.TYPE, "every node", "recorder",
        "once, at the node's end: counters sent_<topic> (e.g. sent_controller_command) = "
        "how many messages the node put in its log batches on that topic"),
    Key(schema.CONTROL.name, schema.CONTROL.type.TYPE, "orchestrator", "every node",
        "'start' once every node's token is up; 'stop' after the plant's last step"),
    Key(f"{schema.LOG}/<node>", "log batch", "every node that sends per-step messages",
        "recorder", "every ~10 ms: each per-step message the node published, byte for byte; "
        "the recorder writes the per-step topics from these batches only"),
    Key(f"{schema.ALIVE}/<node>", "liveliness token", "every node", "orchestrator",
        "declared when the node is ready for 'start'; its going away is the node's end"),
    Key(f"{schema.ALIVE}/orchestrator", "liveliness token", "orchestrator", "every node",
        "while the run lasts: a node whose orchestrator's token goes away stops"),
    Key(schema.RECORDER_SEEN, "recorder/seen reply", "recorder (a queryable)", "every node",
        "asked by a closing node: JSON {\"topics\": {topic: messages recorded}, \"stats\": "
        "[nodes whose Stats are recorded]}; a node closes once it holds what it sent"),
)

#: What a node does, in order (the same life ``bus.runtime.node.NodeRuntime`` gives the rig's own).
LIFECYCLE: tuple[str, ...] = (
    "Open a Zenoh session with the settings under 'zenoh' (peer mode, multicast scouting "
    "off), connecting to the endpoint the run prints (forcerig run --external NODE says "
    "'start them with forcerig node NAME --connect ENDPOINT --can SPEC').",
    "Subscribe to <prefix>/control and to the node's inputs (the controller: "
    "<prefix>/plant/state, and the CAN bus for the sensor's frames).",
    "Declare the liveliness token <prefix>/alive/<node>: the run starts when every node's "
    "token is up.",
    "On {\"cmd\": \"start\"} run: publish each output as JSON (the message's schema; every "
    "field required, seq counting from 0 per key) and add it to the node's log batch.",
    "Send the log batch on <prefix>/log/<node> at least every 10 ms and at the end.",
    "End after the last step (the controller: after answering state n_steps = "
    "run.duration / run.dt), on {\"cmd\": \"stop\"}, or when <prefix>/alive/orchestrator "
    "goes away: publish an Event kind 'done' on <prefix>/event/<node>, then Stats on "
    "<prefix>/stats with the sent_<topic> counters, ask <prefix>/recorder/seen until it "
    "holds them (a few seconds at most), undeclare the token and close the session.",
    "A controller that sees a wrench on the CAN bus decodes it with the DBC: FT_DATA_A "
    "then FT_DATA_B per sample, FT_Counter the sample index mod 256, the wrench in the "
    "sensor frame; sending FT_CMD with FT_CMD_Code BIAS tares it.",
)


def log_batch_format() -> dict[str, Any]:
    """The packing of a log batch (``bus.wire.schema.pack_log``)."""
    return {"records": "one after the other, each: uint16 len(topic) | uint32 len(payload) | "
                       "topic (UTF-8, e.g. controller/command) | payload (the JSON sent)",
            "struct_header": "<HI", "byte_order": "little endian",
            "zenoh_encoding": "application/octet-stream;forcerig.LogBatch"}


def can_format() -> dict[str, Any]:
    """The CAN buses a run may use, and the loopback hub's records (``bus.can.canloop``)."""
    return {
        "dbc": protocol.DBC_RESOURCE,
        "ids": {"FT_CMD": protocol.FT_CMD_ID, "FT_DATA_A": protocol.FT_DATA_A_ID,
                "FT_DATA_B": protocol.FT_DATA_B_ID},
        "specs": {"socketcan:IFACE": "Linux SocketCAN (python-can interface 'socketcan')",
                  "loopback:HOST:PORT": "the rig's CAN hub: a TCP server relaying every "
                                        "frame a client sends to every other client"},
        "loopback_record": {
            "struct": canloop.RECORD.format, "size": canloop.RECORD.size,
            "fields": ["timestamp_ns: sender's time.time_ns() (uint64)",
                       "arbitration_id (uint32)", "length: data bytes 0..8",
                       "flags: bit 0 extended id, 1 remote, 2 error, 3 CAN FD (a "
                       f"{canloop.RECORD_FD.size}-byte record '{canloop.RECORD_FD.format}'), "
                       "4 bit-rate switch, 5 error state, 6 echo",
                       f"version: {canloop.WIRE_VERSION}", "reserved: 0",
                       "data: 8 bytes, the first length used"],
        },
    }


def contract(prefix: str = schema.PREFIX, endpoint: str = EXAMPLE_ENDPOINT) -> dict[str, Any]:
    """The whole contract as one JSON-able document (``keys.json`` of the export)."""
    from forcerig import __version__

    return {
        "forcerig": __version__,
        "prefix": prefix,
        "keys": [{**asdict(k), "key_expr": f"{prefix}/{k.key}"} for k in KEYS],
        "messages": {name: f"schema/{name}.json" for name in schema.BY_TYPE},
        "encoding": "JSON, one object per Zenoh sample (application/json); a non-finite "
                    "float is null, which no receiver takes as a number",
        "zenoh": zenoh_settings("peer", connect=[endpoint], listen=[PEER_LISTEN]),
        "log_batch": log_batch_format(),
        "can": can_format(),
        "lifecycle": list(LIFECYCLE),
    }


def export(out: Path, prefix: str = schema.PREFIX) -> list[Path]:
    """Write the contract into ``out``: ``keys.json``, ``schema/<TYPE>.json`` for every
    message, ``ft_sensor.dbc`` and a ``README.md`` that reads them out; the files written."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "schema").mkdir(exist_ok=True)
    doc = contract(prefix)
    written = [out / "keys.json"]
    written[0].write_text(json.dumps(doc, indent=2) + "\n")
    for m in schema.BY_TYPE.values():
        p = out / "schema" / f"{m.TYPE}.json"
        p.write_text(json.dumps(m.json_schema(), indent=2) + "\n")
        written.append(p)
    written.append(Path(shutil.copyfile(protocol.DBC_PATH, out / protocol.DBC_RESOURCE)))
    written.append(out / "README.md")
    written[-1].write_text(readme(doc))
    return written


def readme(doc: dict[str, Any]) -> str:
    """The contract read out for a person: the keys, the life of a node, the formats."""
    lines = [f"# forcerig {doc['forcerig']}: the wire contract", "",
             "Everything a node of the rig says and hears, for a program written in any "
             "language. Made by `forcerig schema --out DIR`; `keys.json` holds the same as "
             "data.", "", f"Keys under the prefix `{doc['prefix']}`:", "",
             "| key | payload | publisher | readers | when |", "|---|---|---|---|---|"]
    lines += [f"| `{k['key_expr']}` | {k['payload']} | {k['publisher']} | {k['readers']} | "
              f"{k['when']} |" for k in doc["keys"]]
    lines += ["", "Message schemas (JSON Schema 2020-12): `schema/<type>.json`. "
              + doc["encoding"] + ".", "", "## A node's life", ""]
    lines += [f"{i}. {s}" for i, s in enumerate(doc["lifecycle"], 1)]
    lb, cf = doc["log_batch"], doc["can"]
    lines += ["", "## Zenoh settings", "", "```json", json.dumps(doc["zenoh"], indent=2),
              "```", "", "## Log batches", "", f"{lb['records']} ({lb['byte_order']}, "
              f"header `{lb['struct_header']}`; encoding `{lb['zenoh_encoding']}`).", "",
              "## CAN", "", f"The sensor's frames are defined by `{cf['dbc']}` (ids "
              + ", ".join(f"{n} 0x{i:X}" for n, i in cf["ids"].items()) + ").", ""]
    lines += [f"- `{s}`: {what}" for s, what in cf["specs"].items()]
    rec = cf["loopback_record"]
    lines += ["", f"A loopback hub record is {rec['size']} bytes, `{rec['struct']}`:", ""]
    lines += [f"- {f}" for f in rec["fields"]]
    return "\n".join(lines) + "\n"
