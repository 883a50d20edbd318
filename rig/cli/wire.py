"""``forcerig schema`` and ``vcan``: the wire contract and virtual SocketCAN."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from forcerig.errors import RigError
from forcerig.rig.cli import options as opt


def add_schema(sub: Any) -> None:
    """The ``schema`` subcommand's options."""
    sc = sub.add_parser("schema", help="the wire contract: keys, message schemas, the DBC",
                        description="Print, or write into --out DIR, everything a node of the "
                        "rig written without forcerig needs (in any language): every key "
                        "with its publisher, readers and payload, the JSON Schema of every "
                        "message, the Zenoh settings, the log batches' packing, the CAN "
                        "sensor's DBC and the loopback CAN hub's records, and the life of a "
                        "node from its liveliness token to its Stats. Start such a node in "
                        "place of the rig's own with forcerig run --external NODE.")
    sc.add_argument("--out", metavar="DIR", help="write keys.json, README.md, ft_sensor.dbc "
                    "and schema/<type>.json into DIR (default: print the README)")
    sc.add_argument("--prefix", type=opt.prefix, default="forcerig",
                    help="the rig's key prefix (forcerig; a run's --prefix)")
    sc.add_argument("--json", action="store_true", help="print keys.json instead")
    sc.set_defaults(fn=cmd_schema)


def cmd_schema(args: argparse.Namespace) -> int:
    """forcerig schema: the wire contract, to write a node without this package."""
    from forcerig.rig import contract

    prefix = args.prefix
    if args.out is None:
        doc = contract.contract(prefix)
        print(json.dumps(doc, indent=2) if args.json else contract.readme(doc), end="")
        return 0
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise RigError(f"--out {out}: not a folder")
    written = contract.export(out, prefix)
    print(f"wrote the wire contract ({len(written)} files) to {out}/: keys.json, README.md, "
          "ft_sensor.dbc, schema/*.json", file=sys.stderr)
    return 0


def add_vcan(sub: Any) -> None:
    """The ``vcan`` subcommand's options."""
    vc = sub.add_parser("vcan", help="virtual SocketCAN: up, down, status",
                        description="up: load the vcan module and create and raise the "
                        "interfaces (root); down: delete them (root); status: what the kernel "
                        "has and whether each interface is up (exit 1 if not). Where vcan0 "
                        "is up, the rig's CAN bus is socketcan:vcan0 by default.")
    vc.add_argument("action", choices=("up", "down", "status"))
    vc.add_argument("--name", default="vcan0", help="the (first) interface (default vcan0)")
    vc.add_argument("--count", type=int, default=1,
                    help="how many, numbered up from --name (default 1)")
    vc.set_defaults(fn=cmd_vcan)


def cmd_vcan(args: argparse.Namespace) -> int:
    """forcerig vcan up|down|status: virtual SocketCAN interfaces."""
    from forcerig.bus.can import vcan

    names = vcan.interface_names(args.name, args.count)
    if args.action == "status":
        ok, lines = vcan.status(names)
        print("\n".join(lines))
        return 0 if ok else 1
    done = vcan.up(names) if args.action == "up" else vcan.down(names)
    print("\n".join(done))
    return 0
