"""Calibration of a plant profile's free values to targets measured with DCAL only.

``edcal calibrate`` (docs/plant-profiles.md, "Calibrating"): the free values of a profile
(``[calibration] free``, each with its ``range``) are fitted by bounded least squares
(scipy.optimize.least_squares) so that in-process DCAL runs on the profiled plant match a
targets file. The controller is always DCAL (eq. 7-8): EDCAL is the held-out test of the
calibrated plant and is never run here.

Residuals, one per target, weighted by its ``weight``:

- a positive magnitude (RMSE, torque peak): log(model / target), so a factor of two either way
  costs the same;
- a change in percent (payload against nominal): log((100 + model) / (100 + target)), the log of
  the ratio payload / nominal against the target's;
- an envelope [low, high]: log of the ratio of the model's extent to the target's on each side
  (low and high count as two residuals).
"""

from __future__ import annotations

import math
import time
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dualv.tomlconfig import format_problems, is_number, load_toml
from edcal.simulation import simulate
from plant_emulator.profile import PlantProfile, profile_from_dict, profile_toml
from user_errors import ConfigError, UserError

DEFAULT_TARGETS = "paper"
METRICS = {
    "rmse_xy_m": "magnitude",
    "rmse_alpha_deg": "magnitude",
    "torque_peak_nm": "magnitude",
    "payload_change_xy_pct": "change",
    "payload_change_alpha_pct": "change",
    "ex_mm": "envelope",
    "ey_mm": "envelope",
    "ealpha_deg": "envelope",
}


@dataclass(frozen=True)
class Target:
    metric: str
    scenario: str | None
    value: Any
    weight: float
    after_s: float
    note: str

    @property
    def label(self) -> str:
        return self.metric + (f"_{self.scenario}" if self.scenario else "")


@dataclass(frozen=True)
class Targets:
    name: str
    path: str
    targets: tuple[Target, ...]

    @property
    def scenarios(self) -> tuple[str, ...]:
        need = set()
        for t in self.targets:
            need |= {"nominal", "payload"} if t.scenario is None else {t.scenario}
        return tuple(s for s in ("nominal", "payload") if s in need)


def shipped_targets() -> dict[str, Path]:
    return {"paper": Path(str(resources.files("edcal") / "data" / "targets_paper_dcal.toml"))}


def load_targets(name_or_path: str | None = None) -> Targets:
    key = DEFAULT_TARGETS if name_or_path is None else name_or_path
    path = shipped_targets().get(key, Path(key))
    data = load_toml(path, "calibration targets", "give 'paper' or the path of a targets TOML")
    problems: list[str] = []
    if data.get("controller", "dcal") != "dcal":
        problems.append(f"controller = {data.get('controller')!r}: a plant is calibrated with DCAL only "
                        "(EDCAL is the held-out test); set controller = \"dcal\"")
    for key in data:
        if key not in ("name", "controller", "target"):
            problems.append(f"{key}: unknown key (allowed: name, controller, target)")
    out = []
    for n, t in enumerate(data.get("target", [])):
        where = f"target {n + 1}"
        metric = t.get("metric")
        if metric not in METRICS:
            problems.append(f"{where}: metric = {metric!r}: must be one of {', '.join(METRICS)}")
            continue
        extra = set(t) - {"metric", "scenario", "value", "weight", "after_s", "source", "note"}
        if extra:
            problems.append(f"{where} ({metric}): unknown keys {sorted(extra)}")
        scenario = t.get("scenario")
        kind = METRICS[metric]
        if kind == "change":
            scenario = None
        elif scenario not in ("nominal", "payload"):
            problems.append(f"{where} ({metric}): scenario = {scenario!r}: must be 'nominal' or 'payload'")
        value = t.get("value")
        if kind == "envelope":
            if not (isinstance(value, list) and len(value) == 2 and all(is_number(x) for x in value) and value[0] < 0 < value[1]):
                problems.append(f"{where} ({metric}): value must be [low, high] with low < 0 < high")
        elif not is_number(value) or (kind == "magnitude" and value <= 0):
            problems.append(f"{where} ({metric}): value must be a {'positive ' if kind == 'magnitude' else ''}number")
        weight = t.get("weight", 1.0)
        after = t.get("after_s", 0.0)
        if not is_number(weight) or weight <= 0:
            problems.append(f"{where} ({metric}): weight must be a positive number")
        if not is_number(after) or after < 0:
            problems.append(f"{where} ({metric}): after_s must be a non-negative number of seconds")
        out.append(Target(metric, scenario, value, float(weight) if is_number(weight) else 1.0,
                          float(after) if is_number(after) else 0.0, str(t.get("note", ""))))
    if not out and not problems:
        problems.append("no [[target]] entries")
    if problems:
        raise ConfigError(format_problems(f"calibration targets {path}", problems))
    return Targets(str(data.get("name", path.stem)), str(path), tuple(out))


def measure(profile: PlantProfile, targets: Targets, duration_s: float, robot: str | None = None,
            controller_config: str | None = None) -> dict[str, dict]:
    """DCAL on the profiled plant in every scenario the targets need: per scenario the RMSEs,
    the error envelopes and the torque peak after each ``after_s`` asked."""
    afters = sorted({t.after_s for t in targets.targets})
    out: dict[str, dict] = {}
    for scenario in targets.scenarios:
        res, run = simulate("dcal", scenario, duration_s, robot=robot, controller_config=controller_config,
                            keep_records=True, plant_profile=profile)
        rec = run.records[: res["cycles"]]
        m = {"rmse_xy_m": res["rmse_xy_m"], "rmse_alpha_deg": res["rmse_alpha_deg"], "stable": res["stable"]}
        for after in afters:
            w = rec[rec["time"] >= after]
            if len(w) == 0:
                raise UserError(f"--duration {duration_s} s is shorter than a target's after_s = {after} s")
            e = w["pose"] - w["pose_d"]
            m[("ex_mm", after)] = (1e3 * float(e[:, 0].min()), 1e3 * float(e[:, 0].max()))
            m[("ey_mm", after)] = (1e3 * float(e[:, 1].min()), 1e3 * float(e[:, 1].max()))
            m[("ealpha_deg", after)] = (math.degrees(float(e[:, 2].min())), math.degrees(float(e[:, 2].max())))
            m[("torque_peak_nm", after)] = float(np.abs(w["torque"]).max())
        out[scenario] = m
    return out


def model_value(t: Target, measured: dict[str, dict]):
    if t.metric in ("rmse_xy_m", "rmse_alpha_deg"):
        return measured[t.scenario][t.metric]
    if t.metric.startswith("payload_change_"):
        key = "rmse_" + t.metric[len("payload_change_"):-len("_pct")] + ("_m" if "xy" in t.metric else "_deg")
        return 100.0 * (measured["payload"][key] - measured["nominal"][key]) / measured["nominal"][key]
    return measured[t.scenario][(t.metric, t.after_s)]


def residuals(targets: Targets, measured: dict[str, dict]) -> tuple[np.ndarray, list[dict]]:
    """The weighted residual vector and a row per target (target, model, residual)."""
    res: list[float] = []
    rows: list[dict] = []
    for t in targets.targets:
        v = model_value(t, measured)
        kind = METRICS[t.metric]
        if kind == "magnitude":
            r = [math.log(max(v, 1e-30) / t.value)]
        elif kind == "change":
            r = [math.log(max(100.0 + v, 1e-9) / (100.0 + t.value))]
        else:
            lo, hi = v
            r = [math.log(max(-lo, 1e-12) / -t.value[0]), math.log(max(hi, 1e-12) / t.value[1])]
        res += [t.weight * x for x in r]
        rows.append({"target": t.label, "wanted": t.value, "model": list(v) if isinstance(v, tuple) else v,
                     "residual": r if len(r) > 1 else r[0], "weight": t.weight})
    return np.asarray(res), rows


class _Budget(Exception):
    pass


def calibrate(profile: PlantProfile, targets: Targets, duration_s: float, max_evaluations: int,
              robot: str | None = None, controller_config: str | None = None,
              progress: Callable[[int, float, dict], None] | None = None) -> dict:
    """Fit the profile's free values; returns the calibrated profile, the residuals before and
    after, and the evaluations made."""
    from scipy.optimize import least_squares

    if not profile.free:
        raise UserError(f"plant profile {profile.name}: nothing to calibrate; list its free values in "
                        "[calibration] free (each needs a range = [lo, hi])")
    if max_evaluations < 1:
        raise UserError(f"--max-evaluations must be at least 1, got {max_evaluations}")
    lows = np.array([profile.values[k].range[0] for k in profile.free])
    highs = np.array([profile.values[k].range[1] for k in profile.free])
    x0 = np.array([float(np.ravel(profile.values[k].value)[0]) for k in profile.free])
    u0 = (x0 - lows) / (highs - lows)

    def profile_at(u) -> PlantProfile:
        # four significant digits: what a profile file states, and what every evaluation ran
        x = [float(f"{v:.4g}") for v in lows + np.clip(u, 0.0, 1.0) * (highs - lows)]
        updates = {}
        for k, xi in zip(profile.free, x):
            old = profile.values[k].value
            updates[k] = [float(xi)] * 4 if isinstance(old, list) else float(xi)
        return profile.with_values(updates)

    history: list[dict] = []
    best = {"cost": math.inf}
    t0 = time.perf_counter()

    def fun(u):
        if len(history) >= max_evaluations:
            raise _Budget
        p = profile_at(u)
        measured = measure(p, targets, duration_s, robot, controller_config)
        r, rows = residuals(targets, measured)
        if not all(m["stable"] for m in measured.values()):
            r = r + 10.0  # an unstable closed loop is never a fit
        cost = float(0.5 * r @ r)
        entry = {"values": {k: float(np.ravel(p.values[k].value)[0]) for k in profile.free},
                 "cost": cost, "rows": rows}
        history.append(entry)
        if cost < best["cost"]:
            best.update(entry, u=np.array(u, dtype=float))
        if progress is not None:
            progress(len(history), time.perf_counter() - t0, entry)
        return r

    try:
        least_squares(fun, u0, bounds=(0.0, 1.0), diff_step=0.05, x_scale=1.0, max_nfev=max_evaluations)
    except _Budget:
        pass
    start = history[0]
    fitted = profile_at(best["u"])
    note = (f"edcal calibrate: {len(history)} evaluations of DCAL {duration_s:g} s runs against targets "
            f"{targets.name}")
    calibrated = profile.with_values({k: fitted.values[k].value for k in profile.free}, source="calibrated", note=note)
    table = {row["target"]: {"wanted": row["wanted"], "model": row["model"], "residual": row["residual"]} for row in best["rows"]}
    calibrated = PlantProfile(calibrated.name, calibrated.path, calibrated.values, calibrated.free,
                              {"targets": targets.name, "duration_s": duration_s, "evaluations": len(history),
                               "cost_start": start["cost"], "cost": best["cost"], **table})
    return {"profile": calibrated, "start": start, "best": {k: best[k] for k in ("values", "cost", "rows")},
            "evaluations": len(history), "wall_s": time.perf_counter() - t0}


def write_profile(profile: PlantProfile, path: str | Path, header: str) -> None:
    text = profile_toml(profile, header)
    profile_from_dict(tomllib.loads(text), origin=str(path))  # what is written reads back
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
