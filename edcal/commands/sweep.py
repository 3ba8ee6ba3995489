"""``edcal sweep``: parameter sweeps of the in-process closed loop, the way the paper's tuning
procedure (trial and error on the closed loop, section 5.3) was carried out for lambda, sigma
and K (docs/tuning.md).

    edcal sweep --controller dcal --set common.lambda=10,40,140,600 [--set common.sigma=1e5]
                [--scenario nominal] [--duration 20] [--json PATH]

Every combination of the --set values is simulated; the table gives the criteria (eq. 53-54),
the estimates after 5 s and at the end, the torque RMS and the torque chatter (RMS of the change
of the command between cycles: the noise the loop injects into the drives).
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
from rich.console import Console
from rich.table import Table

from edcal.commands._common import add_controller_config_argument, add_plant_profile_argument, json_output_path, positive_float
from edcal.runs import write_json
from edcal.simulation import simulate
from plant_emulator.profile import load_profile as load_plant_profile
from rt_controller.config import CONTROLLERS


def register(sub) -> None:
    p = sub.add_parser("sweep", help="sweep configuration values over in-process runs (tuning)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", choices=CONTROLLERS, default="dcal", help="control law (default: dcal)")
    p.add_argument("--scenario", choices=("nominal", "payload"), default="nominal")
    p.add_argument("--duration", type=positive_float, default=20.0, metavar="S", help="seconds of trajectory per run (default 20)")
    p.add_argument("--set", dest="sets", type=parse_set, action="append", default=[], metavar="KEY=V1,V2",
                   help="configuration key and values to sweep (repeatable); adaptation.gain takes diagonals as K1:K2, "
                        "e.g. adaptation.gain=1:0.02,10:0.2")
    add_controller_config_argument(p)
    add_plant_profile_argument(p)
    p.add_argument("--json", metavar="PATH", type=json_output_path, help="write the rows as JSON ('-' for stdout)")
    p.set_defaults(func=run)


def parse_set(text: str) -> tuple[str, list]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set {text!r}: write KEY=V1,V2,... (e.g. common.lambda=40,140)")
    key, values = text.split("=", 1)
    out = []
    for v in values.split(","):
        v = v.strip()
        if ":" in v:  # a diagonal matrix K1:K2
            try:
                out.append([float(x) for x in v.split(":")])
            except ValueError:
                raise argparse.ArgumentTypeError(f"--set {text!r}: {v!r} is not K1:K2") from None
            continue
        try:
            out.append(float(v))
        except ValueError:
            raise argparse.ArgumentTypeError(f"--set {text!r}: {v!r} is not a number") from None
    return key.strip(), out


def run(args: argparse.Namespace) -> int:
    keys = [k for k, _ in args.sets]
    rows = []
    # wide enough for every column even when the output is not a terminal
    out = Console(highlight=False, markup=False, width=max(120, Console().width))
    quiet = args.json == "-"
    combos = list(itertools.product(*[v for _, v in args.sets])) or [()]
    profile = load_plant_profile(args.plant_profile)  # checked once, before the first run
    for n, combo in enumerate(combos, 1):
        overrides = dict(zip(keys, combo))
        if not quiet:
            out.print(f"[{n}/{len(combos)}] {args.controller} {overrides}", style="dim")
        res, prepared = simulate(args.controller, args.scenario, args.duration, controller_config=args.controller_config, overrides=overrides,
                                 plant_profile=profile)
        rec = prepared.records
        k5 = min(len(rec) - 1, int(5.0 * prepared.config.rate_hz))
        rows.append({
            "overrides": overrides,
            "rmse_xy_m": res["rmse_xy_m"],
            "rmse_alpha_deg": res["rmse_alpha_deg"],
            "theta_hat_5s": rec["theta_hat"][k5].tolist(),
            "theta_hat": res["theta_hat"],
            "torque_rms_nm": res["torque_rms_nm"],
            "torque_chatter_nm": float(np.sqrt(np.mean(np.diff(rec["torque"], axis=0) ** 2))),
            "max_abs_joint_error_rad": res["max_abs_joint_error_rad"],
            "stable": res["stable"],
            "plant_profile": res["plant_profile"],
        })  # fmt: skip
    if args.json:
        write_json(args.json, rows)
    if quiet:
        return 0
    t = Table(title=f"{args.controller}, {args.scenario}, {args.duration:g} s, plant profile {profile.name}", show_edge=False)
    for col in [*keys, "RMSE_xy [m]", "RMSE_a [deg]", "theta@5s", "theta end", "tau RMS", "chatter", "stable"]:
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(
            *[str(r["overrides"][k]) for k in keys],
            f"{r['rmse_xy_m']:.3e}",
            f"{r['rmse_alpha_deg']:.3e}",
            "/".join(f"{x:.4g}" for x in r["theta_hat_5s"]),
            "/".join(f"{x:.4g}" for x in r["theta_hat"]),
            f"{np.mean(r['torque_rms_nm']):.3f}",
            f"{r['torque_chatter_nm']:.3f}",
            "yes" if r["stable"] else "NO",
        )
    out.print(t)
    return 0
