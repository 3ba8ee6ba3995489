"""Arguments and output helpers shared by the sub-commands."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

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


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return v


def json_output_path(text: str) -> str:
    """``--json PATH``: '-' (standard output) or a file that can be written, checked before
    anything runs, so that a run's results are never lost to a bad path at its end."""
    if text == "-":
        return text
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory: give a file name, e.g. {os.path.join(text, 'results.json')}")
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists():
        try:  # the only sure test that a file can be made there (permissions, read-only or special file systems)
            with tempfile.NamedTemporaryFile(dir=parent, prefix=".edcal-probe-"):
                pass
        except OSError as exc:
            raise argparse.ArgumentTypeError(f"cannot write {text!r}: {exc.strerror or exc} in {parent}") from None
    else:
        # created when the results are written; its nearest existing ancestor must be writable
        ancestor = parent
        while not ancestor.exists():
            ancestor = ancestor.parent
        if not ancestor.is_dir() or not os.access(ancestor, os.W_OK):
            raise argparse.ArgumentTypeError(f"cannot write {text!r}: {ancestor} is not a folder this user can write to")
    return text


def console(stderr: bool = False) -> Console:
    """A console for human output. Markup is off: units like "[rad]" must print as written."""
    return Console(stderr=stderr, highlight=False, markup=False)


def dumps(data) -> str:
    return json.dumps(data, indent=2, default=_jsonable)


def add_drive_profile_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--drive-profile", metavar="NAME|PATH", default="edcal-vendor",
        help="what the drives exchange (torque object and unit, feedback, PDOs, watchdogs): a shipped "
             "profile (edcal-vendor, the default; cia402-standard: target torque 0x6071 per mille of "
             "0x6076) or a TOML file written by 'edcal drive-profile --eds FILE'",
    )
