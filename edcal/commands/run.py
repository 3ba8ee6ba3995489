"""``edcal run``: the controller against whatever answers on a CAN bus."""

from __future__ import annotations

import argparse

from edcal.commands._common import add_controller_config_argument, add_robot_argument, console, positive_float
from edcal.commands.simulate import progress_bar, results_table
from edcal.runs import DEFAULT_DURATION_S, write_json
from rt_controller.config import CONTROLLERS


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run a controller against CiA 402 drives on a CAN bus (emulated or real)",
        description=(
            "Finds the four drives, configures them over SDO, enables them, tracks the scenario's "
            "trajectory, ramps down and disables them, and reports the paper's criteria. "
            "--interface/--channel mean what they mean to python-can (uvcan/NAME for the "
            "user-space bus of `edcal emulate`, socketcan/can0 for a real bus)."
        ),
    )
    p.add_argument("--interface", required=True, help="python-can interface (uvcan, socketcan, ...)")
    p.add_argument("--channel", required=True, help="python-can channel (e.g. vcan0, can0)")
    p.add_argument("--controller", choices=CONTROLLERS, default="edcal", help="control law (default: edcal)")
    p.add_argument("--scenario", choices=("nominal", "payload"), default="nominal", help="what the robot carries (reported lumped values)")
    p.add_argument("--duration", type=positive_float, default=DEFAULT_DURATION_S, metavar="S", help="seconds of trajectory (default: 20)")
    p.add_argument("--rate", type=positive_float, default=None, metavar="HZ", help="control rate (default: the configuration's, 10 kHz)")
    p.add_argument("--lockstep", action="store_true", help="lock-step: each cycle waits for the feedback (deterministic; the emulator must run with --lockstep)")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON ('-' for stdout)")
    add_robot_argument(p)
    add_controller_config_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edcal.bus_run import run_over_bus

    quiet = args.quiet or args.json == "-"
    with progress_bar(quiet) as bar:
        task = bar.add_task(f"{args.controller} over {args.interface}/{args.channel}", total=None)
        result = run_over_bus(
            interface=args.interface,
            channel=args.channel,
            controller=args.controller,
            scenario=args.scenario,
            duration_s=args.duration,
            robot=args.robot,
            controller_config=args.controller_config,
            rate_hz=args.rate,
            lockstep=args.lockstep,
            progress=lambda done, total: bar.update(task, completed=done, total=total),
        )
    if args.json:
        write_json(args.json, result)
    if args.json != "-":
        c = console()
        c.print(results_table({args.controller: result}, f"{args.scenario} scenario over {args.interface}/{args.channel}", result["theta_lumped"]))
        c.print(f"{result['cycles']} cycles at {result['rate_hz']:.0f} Hz in {result['wall_s']:.2f} s wall; stop: {result['stop_reason']}")
    return 0 if result["stable"] else 1
