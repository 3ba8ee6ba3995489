"""Arguments and output helpers shared by the sub-commands."""

from __future__ import annotations

import argparse
import json

from rich.console import Console

from edcal.runs import _jsonable


def add_robot_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", metavar="PATH", help="robot description TOML (default: the shipped Dual-V description)")


def add_plant_profile_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plant-profile",
        metavar="NAME|PATH",
        default=None,
        help="the emulated robot's error sources: ideal (default), dualv-lab, or a profile TOML "
        "(docs/plant-profiles.md); the controller never sees it",
    )


def add_controller_config_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--controller-config",
        metavar="PATH",
        help="controller configuration TOML (default: the shipped gains; see rt_controller/data/)",
    )


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number")
    return v


def console(stderr: bool = False) -> Console:
    """A console for human output. Markup is off: units like "[rad]" must print as written."""
    return Console(stderr=stderr, highlight=False, markup=False)


def dumps(data) -> str:
    return json.dumps(data, indent=2, default=_jsonable)
