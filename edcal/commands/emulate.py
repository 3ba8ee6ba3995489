"""``edcal emulate``: four emulated CiA 402 drives and the robot plant on a CAN bus."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from dualv.errors import UserError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "emulate", help="emulate the four CiA 402 drives and the robot on a CAN bus",
        description=(
            "Answer on a CAN bus exactly like the Dual-V's four servo drives (CANopen CiA 301 + "
            "CiA 402, node ids 1..4, object dictionary from drivers/data/edcal_drive.eds) and "
            "integrate the robot's dynamics. In lock-step mode the plant's time advances one "
            "cycle period per SYNC, so a run is deterministic whatever the machine's speed. "
            "Stops on Ctrl-C / SIGTERM (or --duration) and prints an end report: frames, "
            "faults, and bad traffic per kind."),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--interface", required=True, help="python-can interface (socketcan, uvcan, virtual, ...)")
    p.add_argument("--channel", required=True, help="python-can channel (e.g. vcan0)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance the plant by one cycle period per SYNC (required for now: the "
                        "real-time plant clock is not available yet)")
    p.add_argument("--scenario", default="nominal", choices=("nominal", "payload"),
                   help="plant scenario (payload: 4 kg, 0.025 kg m^2 at the platform)")
    p.add_argument("--robot", default=None, help="robot description TOML (default: the shipped one)")
    p.add_argument("--plant", default="robot", choices=("robot", "bench"),
                   help="robot: the Dual-V rigid-body plant; bench: four independent joint inertias "
                        "(bus tests, no robot model)")
    p.add_argument("--cycle-period-us", type=int, default=100,
                   help="plant integration step per SYNC [us]; should equal what the master writes to 0x1006")
    p.add_argument("--nodes", default="1,2,3,4", help="node ids to emulate, joint order")
    p.add_argument("--duration", type=float, default=None, help="stop after this many wall-clock seconds")
    p.add_argument("--json", metavar="PATH", default=None,
                   help="also write the end report as JSON to PATH ('-' for stdout)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def _build_plant(args: argparse.Namespace, n: int):
    period = args.cycle_period_us * 1e-6
    if args.plant == "bench":
        from plant_emulator.drive.bench_plant import BenchPlant

        return BenchPlant(period, n=n)
    try:
        from plant_emulator.plant import build_plant
    except ImportError as exc:
        raise UserError(f"the robot plant is not available ({exc}); use --plant bench") from exc
    if args.robot is not None and not Path(args.robot).is_file():
        raise UserError(f"--robot {args.robot}: no such file")
    return build_plant(args.robot, args.scenario, period)


def run(args: argparse.Namespace) -> int:
    from drivers.cia402.master import open_bus
    from plant_emulator.emulator import Emulator

    if not args.lockstep:
        raise UserError("only lock-step mode is available for now: add --lockstep")
    if args.cycle_period_us <= 0:
        raise UserError(f"--cycle-period-us must be > 0, got {args.cycle_period_us}")
    if args.duration is not None and args.duration <= 0:
        raise UserError(f"--duration must be > 0 seconds, got {args.duration}")
    try:
        node_ids = [int(x, 0) for x in args.nodes.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--nodes must be comma-separated node ids such as 1,2,3,4, got '{args.nodes}'") from None
    if not node_ids or any(not 1 <= n <= 127 for n in node_ids):
        raise UserError(f"--nodes: CANopen node ids are 1..127, got '{args.nodes}'")
    plant = _build_plant(args, len(node_ids))
    bus = open_bus(args.interface, args.channel)
    try:
        emulator = Emulator(bus, plant, node_ids=node_ids, lockstep=True)
        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda s, f: emulator.request_stop(signal.Signals(s).name))
        progress = None if args.quiet else (lambda r: print(
            f"emulate: {r.syncs} SYNC, plant time {r.plant_time_s:.3f} s, {r.frames_received} frames in, "
            f"{r.frames_sent} out", file=sys.stderr, flush=True))
        if not args.quiet:
            print(f"emulate: drives {node_ids} on {args.interface}:{args.channel} (lock-step, "
                  f"{args.plant} plant, {args.cycle_period_us} us per SYNC); Ctrl-C to stop",
                  file=sys.stderr, flush=True)
        try:
            report = emulator.run(duration_s=args.duration, progress=progress)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    finally:
        bus.shutdown()
    text = report.format_text()
    if args.json == "-":
        json.dump(report.to_dict(), sys.stdout, indent=2)
        print()
        print(text, file=sys.stderr)
    else:
        print(text)
        if args.json:
            try:
                Path(args.json).write_text(json.dumps(report.to_dict(), indent=2) + "\n")
            except OSError as exc:
                raise UserError(f"cannot write the report to {args.json}: {exc}") from exc
    return 0
