"""``edcal emulate``: four emulated CiA 402 drives and the robot plant on a CAN bus.

The command parses its arguments into :class:`plant_emulator.assembly.EmulatorOptions`, lets
:func:`plant_emulator.assembly.build` assemble the emulator, and runs it: progress and the end
report on the terminal, SIGINT/SIGTERM to stop.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import signal
import sys
import textwrap

from drivers.bus_budget import CycleConfig, plan_cycle
from drivers.cia402.bus import open_bus
from edcal.commands._common import add_bus_arguments, add_drive_profile_argument, add_json_argument, bit_rates, bus_options
from edcal.runs import write_json
from plant_emulator.assembly import LOCKSTEP_BUSY_POLL_US, EmulatorOptions, build
from plant_emulator.bus_timing.medium import DEFAULT_HOST_QUEUE, DEFAULT_NODE_QUEUE
from plant_emulator.faults import GRAMMAR
from edcal.runs import write_json
from user_errors import UserError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "emulate", help="emulate the four CiA 402 drives and the robot on a CAN bus",
        description=textwrap.fill(
            "Answer on a CAN bus exactly like the Dual-V's four servo drives (CANopen CiA 301 + "
            "CiA 402, node ids 1..4, object dictionary from the EDS of --drive-profile, drivers/data/edcal_drive.eds by default, ratings "
            "from the robot description) and integrate the robot's dynamics. With --lockstep the "
            "plant's time advances one cycle period per SYNC, so a run is deterministic whatever "
            "the machine's speed. Without it the plant's time follows the wall clock: each SYNC "
            "integrates the time since the previous one, the robot keeps moving (and coasting) "
            "between SYNCs, a late master's drives keep the last torque, and the drives' RPDO and "
            "SYNC watchdogs run in real time; the process then polls the bus without sleeping "
            "(it takes a core; pin it with --cpu). Stops on Ctrl-C / SIGTERM (or --duration) and "
            "prints an end report: frames, faults, bad traffic per kind, SYNC timing, injections.", 88),
        epilog=GRAMMAR + "\n\nexamples:\n"
               "  edcal emulate --interface uvcan --channel vcan0 --lockstep\n"
               "  edcal emulate --interface uvcan --channel vcan0 --cpu 1 --json report.json\n"
               "  edcal emulate --interface uvcan --channel vcan0 --lockstep --inject fault:node=2,at=1.5 \\\n"
               "      --inject drop:dir=tx,p=0.01,ids=tpdo2 --seed 7\n"
               "  edcal emulate --interface uvcan --channel vcan0 --cycle-period-us 2000 --bus-timing \\\n"
               "      --bitrate 1000000    # the drives behind a 1 Mbit/s classic CAN bus",
        formatter_class=_Formatter)
    add_bus_arguments(p, bitrate_help="nominal (arbitration) bit rate [bit/s] of the bus, e.g. 1M or 500k: passed to "
                                      "python-can and, with --bus-timing, the modelled wire's (default there 1M)",
                      fd_help="CAN FD on the drives' bus (python-can's fd; SocketCAN is opened with it always, so the "
                              "drives answer a master's CAN FD SYNC in kind)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance the plant by one cycle period per SYNC (default: real time, the plant "
                        "follows the wall clock)")
    p.add_argument("--scenario", default="nominal", choices=("nominal", "payload"),
                   help="plant scenario (payload: 4 kg, 0.025 kg m^2 at the platform)")
    p.add_argument("--robot", default=None, help="robot description TOML (default: the shipped one)")
    p.add_argument("--plant-profile", default=None, metavar="NAME|PATH",
                   help="robot plant: its error sources, ideal (default), dualv-lab or a profile TOML "
                        "(docs/plant-profiles.md)")
    p.add_argument("--plant", default="robot", choices=("robot", "bench"),
                   help="robot: the Dual-V rigid-body plant; bench: four independent joint inertias "
                        "(bus tests, no robot model)")
    p.add_argument("--cycle-period-us", type=int, default=100,
                   help="nominal SYNC period [us]: the plant's step per SYNC in lock-step, its "
                        "integration step in real time; should equal what the master writes to 0x1006")
    p.add_argument("--substeps", type=int, default=1,
                   help="robot plant: integration sub-steps per cycle period")
    p.add_argument("--nodes", default="1,2,3,4", help="node ids to emulate, joint order")
    p.add_argument("--duration", type=float, default=None, help="stop after this many wall-clock seconds")
    p.add_argument("--cpu", type=int, default=None, metavar="N",
                   help="pin the process to CPU N (the controller should run on another one)")
    p.add_argument("--busy-poll-us", type=float, default=None, metavar="US",
                   help="after each frame, poll the bus this long without sleeping; negative: always "
                        f"(default: always in real time, {LOCKSTEP_BUSY_POLL_US:.0f} us in lock-step; 0: wait in the kernel "
                        "for each frame and leave the CPU to others between SYNCs, as `edcal demo` does; always with --bus-timing)")
    p.add_argument("--inject", action="append", default=[], metavar="SPEC",
                   help="inject a fault (repeatable); SPEC grammar below")
    p.add_argument("--seed", type=int, default=0, help="seed of the random choices of --inject (drops, garbage)")
    p.add_argument("--allow-remote-faults", action="store_true",
                   help="let an SDO write of 0x2F00 raise that drive fault (commissioning drills); without "
                        "it any device on the bus is refused (abort 0x08000020)")
    add_json_argument(p, "the end report as JSON (besides the text)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_drive_profile_argument(p)
    timing = p.add_argument_group(
        "bus timing (real time only)",
        "Give the bus the timing of a physical one: every frame occupies it for its worst-case "
        "wire time, one at a time, the lowest identifier first when several wait (each drive and "
        "the host queue their own frames in order); frames offered to a full transmit queue are "
        "dropped and counted. The end report shows the load, how long frames waited and what was "
        "dropped. Without it the virtual bus delivers every frame at once.")
    timing.add_argument("--bus-timing", action="store_true",
                        help="model the wire (see above); the controller sees what a real bus does to its loop")
    timing.add_argument("--host-queue", type=int, default=DEFAULT_HOST_QUEUE, metavar="N",
                        help="frames the controller's interface queues (SocketCAN txqueuelen)")
    timing.add_argument("--node-queue", type=int, default=DEFAULT_NODE_QUEUE, metavar="N",
                        help="transmit buffers of each drive")
    p.set_defaults(func=run)


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the option help (where there is one to show), the epilog as written."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default in ([], {}) \
                or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _cycle_wire_text(timing, node_ids: list[int], period_us: int) -> str:
    """What one SYNC cycle of these drives takes on the modelled wire, next to the period: in
    classic frames and, with a data bit rate, in CAN FD frames with bit-rate switching (the
    master's frames decide which; the drives answer in the format of its SYNC)."""
    formats = [("classic frames", False)] + ([("CAN FD frames with BRS", True)] if timing.data_bitrate else [])
    parts = []
    for label, fd in formats:
        budget = plan_cycle(CycleConfig(rate_hz=1e6 / period_us, timing=timing, node_ids=tuple(node_ids), fd=fd, brs=fd))
        verdict = "fits" if budget.fits else "does NOT fit: frames will queue up and be dropped"
        parts.append(f"{budget.buses[0].cycle_time_s * 1e6:.0f} us in {label} ({verdict})")
    return "one cycle takes " + ", ".join(parts) + f" for a {period_us} us period"


def _pin(cpu: int) -> None:
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        raise UserError("--cpu: this system cannot pin a process to a CPU") from None
    if cpu not in allowed:
        raise UserError(f"--cpu {cpu}: this process may run on CPUs {allowed} only")
    os.sched_setaffinity(0, {cpu})


#: The modelled wire's bit rate when --bitrate is not given (--bus-timing).
MODELLED_BITRATE = 1_000_000


def _options(args: argparse.Namespace) -> EmulatorOptions:
    try:
        node_ids = tuple(int(x, 0) for x in args.nodes.split(",") if x.strip())
    except ValueError:
        raise UserError(f"--nodes must be comma-separated node ids such as 1,2,3,4, got '{args.nodes}'") from None
    return EmulatorOptions(
        node_ids=node_ids, lockstep=bool(args.lockstep), plant=args.plant, scenario=args.scenario,
        robot=args.robot, plant_profile=args.plant_profile, cycle_period_us=args.cycle_period_us, substeps=args.substeps,
        busy_poll_us=args.busy_poll_us, inject=tuple(args.inject), seed=args.seed,
        allow_remote_faults=args.allow_remote_faults, bus_timing=args.bus_timing,
        bitrate=bit_rates(args)[0] or MODELLED_BITRATE, data_bitrate=bit_rates(args)[1], host_queue=args.host_queue,
        node_queue=args.node_queue, drive_profile=args.drive_profile)


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0:
        raise UserError(f"--duration must be > 0 seconds, got {args.duration}")
    if args.busy_poll_us is not None and not math.isfinite(args.busy_poll_us):
        raise UserError("--busy-poll-us must be a number of microseconds (negative: always)")
    options = _options(args)
    options.check()  # before the process is pinned
    if args.cpu is not None:
        _pin(args.cpu)
    lockstep = options.lockstep
    # SocketCAN delivers CAN FD frames only to sockets that ask for them; a master may send its
    # SYNC and RPDOs as FD frames (edcal run --fd), and the drives answer in kind.
    bus_kwargs = bus_options(args)
    if args.interface == "socketcan":
        bus_kwargs.setdefault("fd", True)
    if args.interface == "uvcan" and options.busy_poll_s == 0.0:
        # an emulator that sleeps in the kernel for each frame is woken sooner by a frame on its
        # socket than by a frame in a shared memory queue and the byte that wakes it
        bus_kwargs.setdefault("shared_memory", False)
    setup = build(options, lambda: open_bus(args.interface, args.channel, **bus_kwargs))
    emulator, bus, plan, timing = setup.emulator, setup.bus, setup.plan, setup.timing
    node_ids = list(options.node_ids)
    mode = "lock-step" if lockstep else "real time"
    try:
        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda s, f: emulator.request_stop(signal.Signals(s).name))
        progress = None if args.quiet else (lambda r: print(
            f"emulate: {r.syncs} SYNC, plant time {r.plant_time_s:.3f} s"
            + (f" / {r.wall_since_first_sync_s:.3f} s wall since the first SYNC" if not lockstep else "")
            + f", {r.frames_received} frames in, {r.frames_sent} out", file=sys.stderr, flush=True))
        if not args.quiet:
            pinned = f", CPU {args.cpu}" if args.cpu is not None else ""
            print(f"emulate: drives {node_ids} on {args.interface}:{args.channel} ({mode}, "
                  f"{args.plant} plant, {args.cycle_period_us} us per SYNC{pinned}); Ctrl-C to stop",
                  file=sys.stderr, flush=True)
            for line in plan.describe():
                print(f"emulate: will inject: {line}", file=sys.stderr, flush=True)
            if timing is not None:
                print(f"emulate: {bus.channel_info}; {_cycle_wire_text(timing, node_ids, args.cycle_period_us)}",
                      file=sys.stderr, flush=True)
        try:
            # Real time: the garbage collector out of the SYNC path, as in the controller (a
            # collection stalls the answer by hundreds of microseconds; reference counting
            # frees what the cyclic path allocates).
            if not lockstep:
                gc.collect()
                gc.freeze()
                gc.disable()
            try:
                report = emulator.run(duration_s=args.duration, progress=progress)
            finally:
                gc.enable()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    finally:
        bus.shutdown()
    text = report.format_text()
    if args.json == "-":
        write_json("-", report.to_dict())
        print(text, file=sys.stderr)
    else:
        print(text)
        write_json(args.json, report.to_dict())
    return 0
