"""Controller configuration: a TOML file validated once at start-up.

The shipped defaults (``rt_controller/data/controller_default.toml``) hold the paper's gains
(section 5.3) and this project's choice of lambda, sigma and K (docs/tuning.md). Validation refuses what breaks the
stability conditions or makes no sense, with a message that says why:

- alpha_p <= 1 or alpha_v <= 1: Theorem 1 needs alpha_p > 1 and alpha_v > 1 (the bounds of
  eq. 14-15 hold globally only then);
- a non-positive gain, delta, lambda or sigma: the Lyapunov argument (eq. 20-33) needs
  positive Kp, Kv (their lower bounds Kpm = kp0 delta_p^(alpha_p - 1), Kvm likewise), lambda
  and sigma;
- an adaptation gain K that is not symmetric positive definite: V of eq. 20 contains
  Theta_tilde^T K^-1 Theta_tilde.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from user_errors import ConfigError
from dualv.tomlconfig import format_problems, is_number, load_toml, suggest, unwrap

CONTROLLERS = ("pd", "dcal", "edcal")
#: The following-error limit may not exceed the cycle step's divergence bound (SafetyLimits).
MAX_FOLLOWING_ERROR_RAD = 0.5
#: The fastest rate a configuration may ask for (twice the paper's 10 kHz).
MAX_RATE_HZ = 20_000.0
DEFAULT_CONFIG = "controller_default.toml"


def default_config_path() -> Path:
    return Path(str(resources.files("rt_controller") / "data" / DEFAULT_CONFIG))


@dataclass(frozen=True)
class ControllerConfig:
    """Validated gains of one control law (``kind``) plus what all laws share."""

    kind: str  # "pd" | "dcal" | "edcal"
    rate_hz: float
    lam: float  # lambda of eq. 6 [1/s]
    sigma: float  # sigma of eq. 7/11
    projection: bool
    kp: float  # constant gains (pd, dcal)
    kv: float
    kp0: float  # nonlinear gains (edcal, eq. 13)
    alpha_p: float
    delta_p: float
    kv0: float
    alpha_v: float
    delta_v: float
    adaptation_gain: np.ndarray  # K (2 x 2)
    theta_initial: np.ndarray  # (2,)
    compensation_coulomb: float
    compensation_viscous: float
    compensation_smoothing_velocity: float
    torque_limit: float
    following_error: float = 0.05
    path: str = ""
    sources: dict[str, str] = field(default_factory=dict, compare=False)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def adaptive(self) -> bool:
        return self.kind in ("dcal", "edcal")

    def summary(self) -> dict[str, Any]:
        d: dict[str, Any] = {"controller": self.kind, "rate_hz": self.rate_hz, "lambda": self.lam, "projection": self.projection}
        if self.kind == "edcal":
            d.update(kp0=self.kp0, alpha_p=self.alpha_p, delta_p=self.delta_p, kv0=self.kv0, alpha_v=self.alpha_v, delta_v=self.delta_v)
        else:
            d.update(kp=self.kp, kv=self.kv)
        if self.adaptive:
            d.update(sigma=self.sigma, adaptation_gain=self.adaptation_gain.tolist())
        return d


_SECTIONS: dict[str, tuple[str, ...]] = {
    "loop": ("rate_hz",),
    "common": (
        "lambda",
        "sigma",
        "projection",
        "compensation_coulomb",
        "compensation_viscous",
        "compensation_smoothing_velocity",
    ),
    "pd": ("kp", "kv"),
    "dcal": ("kp", "kv"),
    "edcal": ("kp0", "alpha_p", "delta_p", "kv0", "alpha_v", "delta_v"),
    "adaptation": ("gain", "initial"),
    "limits": ("torque", "following_error"),
}


#: Sections other modules validate: [telemetry] (rt_controller.telemetry.config.TelemetryConfig).
OPTIONAL_SECTIONS = ("telemetry",)


def load_section(name: str, path: str | Path | None = None) -> dict | None:
    """The raw table ``[name]`` of a controller configuration file (None if absent)."""
    p = Path(path) if path is not None else default_config_path()
    data = load_toml(p, "controller configuration", "give the path of a TOML file with --controller-config")
    table = data.get(name)
    if table is not None and not isinstance(table, dict):
        raise ConfigError(f"controller configuration {p}: [{name}] must be a table")
    return table


def load_controller_config(kind: str, path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> ControllerConfig:
    """Load the configuration of law ``kind`` from ``path`` (default: the shipped file).

    ``overrides`` maps dotted keys (``"common.lambda"``, ``"loop.rate_hz"``) to values that
    replace the file's, validated the same way (the command line's ``--rate`` uses this).
    """
    p = Path(path) if path is not None else default_config_path()
    data = load_toml(p, "controller configuration", "give the path of a TOML file with --controller-config")
    return config_from_dict(kind, data, origin=str(p), overrides=overrides)


def config_from_dict(kind: str, data: dict[str, Any], origin: str = "<dict>", overrides: dict[str, Any] | None = None) -> ControllerConfig:
    what = f"controller configuration {origin}"
    if kind not in CONTROLLERS:
        raise ConfigError(f"unknown controller {kind!r}: choose one of {', '.join(CONTROLLERS)}")
    problems: list[str] = []
    raw: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for key in data:
        if key not in _SECTIONS and key not in OPTIONAL_SECTIONS:
            problems.append(f"[{key}]: unknown section{suggest(key, list(_SECTIONS) + list(OPTIONAL_SECTIONS))}")
    for section, keys in _SECTIONS.items():
        table = data.get(section)
        if table is None:
            problems.append(f"[{section}]: missing section (it must define {', '.join(keys)})")
            continue
        if not isinstance(table, dict):
            problems.append(f"[{section}]: must be a table")
            continue
        for key in table:
            if key not in keys:
                problems.append(f"{section}.{key}: unknown field{suggest(key, keys)}")
        for key in keys:
            dotted = f"{section}.{key}"
            if key not in table:
                problems.append(f"{dotted}: missing")
                continue
            value, src, err = unwrap(table[key])
            if err:
                problems.append(f"{dotted}: {err}")
                continue
            raw[dotted] = value
            sources[dotted] = src
    for dotted, value in (overrides or {}).items():
        if dotted not in raw and not any(dotted == f"{s}.{k}" for s, ks in _SECTIONS.items() for k in ks):
            problems.append(f"override {dotted}: unknown field")
            continue
        raw[dotted] = value
        sources[dotted] = "user"
    if problems:
        raise ConfigError(format_problems(what, problems))

    def num(dotted: str, rule: str, why: str = "") -> float:
        v = raw[dotted]
        if not is_number(v):
            problems.append(f"{dotted} = {v!r}: must be a finite number")
            return math.nan
        v = float(v)
        ok = {"pos": v > 0, "nonneg": v >= 0, "gt1": v > 1}[rule]
        if not ok:
            text = {"pos": "must be positive", "nonneg": "must not be negative", "gt1": "must be greater than 1"}[rule]
            problems.append(f"{dotted} = {v!r}: {text}{why}")
        return v

    rate = num("loop.rate_hz", "pos")
    lam = num("common.lambda", "pos", " (lambda > 0 makes r = e_dot + lambda e a stable filter of e, eq. 6)")
    sigma = num("common.sigma", "pos", " (sigma > 0 bounds the desired-trajectory substitution error, eq. 26-27)")
    comp_c = num("common.compensation_coulomb", "nonneg")
    comp_v = num("common.compensation_viscous", "nonneg")
    comp_s = num("common.compensation_smoothing_velocity", "pos")
    projection = raw["common.projection"]
    if not isinstance(projection, bool):
        problems.append(f"common.projection = {projection!r}: must be true or false")
    kp = kv = kp0 = alpha_p = delta_p = kv0 = alpha_v = delta_v = math.nan
    gain_why = " (Kp and Kv must be positive definite for the Lyapunov function of eq. 20 to decrease)"
    if kind in ("pd", "dcal"):
        kp = num(f"{kind}.kp", "pos", gain_why)
        kv = num(f"{kind}.kv", "pos", gain_why)
    else:
        kp0 = num("edcal.kp0", "pos", gain_why)
        kv0 = num("edcal.kv0", "pos", gain_why)
        theorem = " (Theorem 1 needs alpha_p > 1 and alpha_v > 1 for the gain bounds of eq. 14-15)"
        alpha_p = num("edcal.alpha_p", "gt1", theorem)
        alpha_v = num("edcal.alpha_v", "gt1", theorem)
        delta_p = num("edcal.delta_p", "pos", " (delta_p > 0 keeps the gain finite at e = 0, eq. 13a)")
        delta_v = num("edcal.delta_v", "pos", " (delta_v > 0 keeps the gain finite at r = 0, eq. 13b)")
    torque_limit = num("limits.torque", "pos")
    following_error = num("limits.following_error", "pos")
    if following_error > MAX_FOLLOWING_ERROR_RAD:
        problems.append(f"limits.following_error = {following_error!r}: at most {MAX_FOLLOWING_ERROR_RAD} rad; a larger limit "
                        "switches the following-error protection off (the loop also stops a run whose joint error "
                        f"passes {MAX_FOLLOWING_ERROR_RAD} rad as diverged)")
    if rate > MAX_RATE_HZ:
        problems.append(f"loop.rate_hz = {rate!r}: at most {MAX_RATE_HZ:g} Hz; a shorter period than "
                        f"{1e6 / MAX_RATE_HZ:g} us leaves no time for a CiA 402 cycle (SYNC, four TPDOs, four RPDOs) "
                        "even on CAN FD, nor for the law itself")

    gain = raw["adaptation.gain"]
    K = _matrix2(gain)
    if K is None:
        problems.append(f"adaptation.gain = {gain!r}: must be a 2 x 2 matrix [[a, b], [c, d]] or a diagonal [a, d]")
    else:
        if not np.allclose(K, K.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(K).max()))):
            problems.append(f"adaptation.gain = {K.tolist()}: must be symmetric (K^-1 appears in the Lyapunov function, eq. 20)")
        elif not np.all(np.linalg.eigvalsh(K) > 0):
            problems.append(
                f"adaptation.gain = {K.tolist()}: must be positive definite (eigenvalues "
                f"{np.round(np.linalg.eigvalsh(K), 6).tolist()}); eq. 8 and 20 need K > 0"
            )
    theta0 = raw["adaptation.initial"]
    if not (isinstance(theta0, list) and len(theta0) == 2 and all(is_number(x) for x in theta0)):
        problems.append(f"adaptation.initial = {theta0!r}: must be [m_tp, I_tp], two numbers")
        theta0 = [0.0, 0.0]
    if problems:
        raise ConfigError(format_problems(what, problems))
    return ControllerConfig(
        kind=kind,
        rate_hz=rate,
        lam=lam,
        sigma=sigma,
        projection=bool(projection),
        kp=kp,
        kv=kv,
        kp0=kp0,
        alpha_p=alpha_p,
        delta_p=delta_p,
        kv0=kv0,
        alpha_v=alpha_v,
        delta_v=delta_v,
        adaptation_gain=K,
        theta_initial=np.asarray(theta0, dtype=float),
        compensation_coulomb=comp_c,
        compensation_viscous=comp_v,
        compensation_smoothing_velocity=comp_s,
        torque_limit=torque_limit,
        following_error=following_error,
        path=origin,
        sources=sources,
    )


def _matrix2(value) -> np.ndarray | None:
    if isinstance(value, list) and len(value) == 2 and all(is_number(x) for x in value):
        return np.diag([float(value[0]), float(value[1])])
    if (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(r, list) and len(r) == 2 and all(is_number(x) for x in r) for r in value)
    ):
        return np.array(value, dtype=float)
    return None
