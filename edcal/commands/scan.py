"""``edcal scan``: which drives answer on a CAN bus and whether they are set up as the driver expects."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from drivers.cia402.master import Cia402Master, open_bus
from drivers.cia402.scan import scan_nodes
from user_errors import UserError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "scan", help="list the CiA 402 drives on a CAN bus and check their configuration",
        description=(
            "Listen for heartbeats, probe the expected node ids by SDO, and read each drive's "
            "identity (0x1018), device type (0x1000), NMT and CiA 402 state, mode of operation "
            "and PDO configuration. Each drive is compared with what the driver configures; "
            "differences are listed (configure fixes the parameters, not the device type). "
            "Read-only: nothing is written, no NMT command is sent. Exit status 0 when every "
            "node answers and matches, 1 otherwise."),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--interface", required=True, help="python-can interface (socketcan, uvcan, virtual, ...)")
    p.add_argument("--channel", required=True, help="python-can channel (e.g. vcan0, can0)")
    p.add_argument("--nodes", default="1,2,3,4", help="node ids to look for, comma separated, joint order")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to listen for heartbeats")
    p.add_argument("--sdo-timeout", type=float, default=0.5, help="seconds to wait for each SDO answer")
    p.add_argument("--eds", default=None,
                   help="EDS of the drives (default: the emulated drive's, drivers/data/edcal_drive.eds)")
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of a table")
    p.set_defaults(func=run)


def _node_ids(text: str) -> list[int]:
    try:
        ids = [int(x, 0) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--nodes must be comma-separated node ids such as 1,2,3,4, got '{text}'") from None
    bad = [n for n in ids if not 1 <= n <= 127]
    if not ids or bad:
        raise UserError(f"--nodes: CANopen node ids are 1..127, got '{text}'")
    return ids


def run(args: argparse.Namespace) -> int:
    ids = _node_ids(args.nodes)
    if args.timeout <= 0 or args.sdo_timeout <= 0:
        raise UserError("--timeout and --sdo-timeout must be > 0 seconds")
    if args.eds is not None and not Path(args.eds).is_file():
        raise UserError(f"--eds {args.eds}: no such file")
    bus = open_bus(args.interface, args.channel)
    try:
        if not args.json:
            print(f"scanning {args.interface}:{args.channel} for nodes {ids} ...", file=sys.stderr)
        try:
            master = Cia402Master(bus, ids, sdo_timeout_s=args.sdo_timeout, eds_path=args.eds)
        except Exception as exc:  # an EDS canopen cannot parse, or one without the mapped objects
            if args.eds is None:
                raise
            raise UserError(f"--eds {args.eds}: not usable for this driver: {exc}") from exc
        scans = scan_nodes(master, args.timeout)
    finally:
        bus.shutdown()
    if args.json:
        json.dump({"interface": args.interface, "channel": args.channel,
                   "nodes": [s.to_dict() for s in scans],
                   "all_match": all(s.matches for s in scans)}, sys.stdout, indent=2)
        print()
    else:
        _print_table(scans)
    return 0 if all(s.matches for s in scans) else 1


def _hex(v, width=8) -> str:
    return "-" if v is None else f"0x{int(v):0{width}X}"


def _print_table(scans) -> None:
    console = Console()
    table = Table(title="CANopen nodes")
    for col in ("node", "heard", "NMT", "device type", "CiA 402 state", "mode", "matches"):
        table.add_column(col, no_wrap=True)
    for s in scans:
        if not s.answered:
            table.add_row(str(s.node_id), "-", "-", "-", "-", "-", "[red]no answer[/red]")
            continue
        table.add_row(str(s.node_id), s.heard or "-", s.nmt_state or "?", _hex(s.device_type),
                      s.cia402_state or "-", f"{s.mode}/{s.mode_display}",
                      "[green]yes[/green]" if s.matches else "[yellow]no[/yellow]")
    console.print(table)
    for s in scans:
        if not s.answered:
            continue
        console.print(f"node {s.node_id}: {s.device_name!s}, vendor {_hex(s.vendor_id)}, product "
                      f"{_hex(s.product_code)}, revision {_hex(s.revision)}, serial {_hex(s.serial)}",
                      markup=False)
        for p in s.pdos:
            console.print(f"  {p.name} 0x{p.cob_id:03X} {'valid' if p.valid else 'off  '} type "
                          f"{p.transmission_type:3d} [{', '.join(p.mapping)}]", markup=False)
        for m in s.mismatches:
            console.print(f"  differs: {m}", markup=False)
        for e in s.errors:
            console.print(f"  [red]{e}[/red]")
