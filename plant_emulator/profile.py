"""Plant profiles: the real robot's error sources, as data, for the emulated plant only.

A profile is a TOML overlay on the robot description (docs/plant-profiles.md). The emulated
plant reads it; the controller never does and keeps its own model (the description and the
lumped model of eq. 39), so everything in a profile is a mismatch the controller must live
with: friction beyond the description's, cogging and torque ripple, a slower current loop, a
transport delay, a torque-constant error, a deadband, a coarser or noisier encoder, a filtered
velocity estimate, inertia and geometric errors, a gravity vector.

Every value is an inline table ``{ value = ..., unit = "...", source = "...", note = "...",
range = [lo, hi] }``: ``source`` is one of :data:`SOURCES`, ``unit`` (when given) must be the
field's unit, ``range`` (optional) bounds the value for calibration and robustness studies.
Per-joint values are a number (every joint) or a list of four. Validation collects every
problem and names the field, like the robot description's (:mod:`dualv.description`).

The shipped ``ideal`` profile is empty: the plant is then bit-identical to the plant without a
profile. :func:`profile_arrays` turns a profile into the flat array the plant's kernels read
(:data:`PR_SIZE` values, layout below).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dualv.tomlconfig import format_problems, is_number, load_toml, suggest
from user_errors import ConfigError

#: Where a profile value comes from.
SOURCES = ("paper", "datasheet", "literature", "assumed", "calibrated")

#: The longest extra transport delay a profile may declare [SYNC periods].
MAX_DELAY_PERIODS = 8

DEFAULT_PROFILE = "ideal"

# Schema: section -> key -> (kind, unit, neutral value). Kinds:
#   j_nonneg / j_pos / j_real / j_frac / j_gt_m1: a number or four (per joint), >= 0, > 0, any,
#     in [0, 0.5), > -1;  j_int_pos: a positive integer or four;  int_nonneg, int_pos, int_any:
#     one integer;  base4x2: four [dx, dy] pairs;  real: one number;  vec2: two numbers.
_SCHEMA: dict[str, dict[str, tuple[str, str, Any]]] = {
    "friction": {
        "coulomb_positive": ("j_nonneg", "N m", None),
        "coulomb_negative": ("j_nonneg", "N m", None),
        "viscous": ("j_nonneg", "N m s/rad", None),
        "stribeck_torque": ("j_nonneg", "N m", 0.0),
        "stribeck_velocity": ("j_pos", "rad/s", 0.05),
        "smoothing_velocity": ("j_pos", "rad/s", None),
    },
    "cogging": {
        "periods_per_rev": ("j_int_pos", "1/rev", 1),
        "amplitude": ("j_nonneg", "N m", 0.0),
        "phase": ("j_real", "rad", 0.0),
    },
    "ripple": {
        "periods_per_rev": ("j_int_pos", "1/rev", 1),
        "fraction": ("j_frac", "", 0.0),
        "phase": ("j_real", "rad", 0.0),
    },
    "drive": {
        "current_loop_time_constant": ("nonneg", "s", None),
        "extra_delay_periods": ("int_nonneg", "periods", 0),
        "torque_gain": ("j_pos", "", 1.0),
        "deadband": ("j_nonneg", "N m", 0.0),
    },
    "encoder": {
        "lines": ("j_int_pos", "lines/rev", None),
        "quadrature": ("j_int_pos", "", None),
        "interpolation": ("j_int_pos", "", None),
        "interpolation_error": ("j_frac", "line periods", 0.0),
        "noise": ("j_nonneg", "counts", 0.0),
        "seed": ("int_pos", "", 1),
        "velocity_filter_time_constant": ("j_nonneg", "s", 0.0),
    },
    "model_error": {
        "arm_inertia": ("j_gt_m1", "", 0.0),
        "base_joints": ("base4x2", "m", None),
        "crank_length": ("real", "m", 0.0),
        "coupler_length": ("real", "m", 0.0),
    },
    "mounting": {
        "gravity": ("vec2", "m/s^2", None),
    },
}

_ENTRY_KEYS = {"value", "unit", "source", "note", "range"}
_KIND_TEXT = {
    "j_nonneg": "a non-negative number or four (one per joint)",
    "j_pos": "a positive number or four (one per joint)",
    "j_real": "a finite number or four (one per joint)",
    "j_frac": "a number in [0, 0.5) or four (one per joint)",
    "j_gt_m1": "a number > -1 or four (a relative error, one per joint)",
    "j_int_pos": "a positive integer or four (one per joint)",
    "int_nonneg": "a non-negative integer",
    "int_pos": "a positive integer",
    "base4x2": "four [dx, dy] pairs (m), one per leg",
    "real": "a finite number",
    "vec2": "two finite numbers",
    "nonneg": "a non-negative number",
}


def _check_scalar(kind: str, x: Any) -> str | None:
    """Error text for one number of a field of ``kind`` (None when it is acceptable)."""
    integer = kind in ("j_int_pos", "int_nonneg", "int_pos")
    if integer:
        if not isinstance(x, int) or isinstance(x, bool):
            return "must be an integer"
    elif not is_number(x):
        return "must be a finite number"
    if kind in ("j_nonneg", "int_nonneg", "nonneg") and x < 0:
        return "must not be negative"
    if kind in ("j_pos", "j_int_pos", "int_pos") and not x > 0:
        return "must be positive"
    if kind == "j_frac" and not 0.0 <= x < 0.5:
        return "must be in [0, 0.5)"
    if kind == "j_gt_m1" and not x > -1.0:
        return "must be greater than -1 (a relative error)"
    return None


def _check_value(kind: str, raw: Any) -> tuple[Any, str | None]:
    """(value, error): per-joint kinds become four numbers."""
    if kind.startswith("j_"):
        vals = raw if isinstance(raw, list) else [raw] * 4
        if len(vals) != 4:
            return None, f"must be {_KIND_TEXT[kind]}"
        for x in vals:
            err = _check_scalar(kind, x)
            if err:
                return None, f"{err} ({_KIND_TEXT[kind]})"
        return [int(x) if kind == "j_int_pos" else float(x) for x in vals], None
    if kind in ("int_nonneg", "int_pos", "real", "nonneg"):
        err = _check_scalar(kind, raw)
        return (None, err) if err else ((int(raw) if kind.startswith("int") else float(raw)), None)
    if kind == "vec2":
        if not isinstance(raw, list) or len(raw) != 2 or not all(is_number(x) for x in raw):
            return None, f"must be {_KIND_TEXT[kind]}"
        return [float(x) for x in raw], None
    if kind == "base4x2":
        if not isinstance(raw, list) or len(raw) != 4 or not all(
            isinstance(r, list) and len(r) == 2 and all(is_number(x) for x in r) for r in raw
        ):
            return None, f"must be {_KIND_TEXT[kind]}"
        return [[float(x) for x in r] for r in raw], None
    raise AssertionError(kind)


def _flat(value: Any) -> list[float]:
    if isinstance(value, list):
        out: list[float] = []
        for v in value:
            out.extend(_flat(v))
        return out
    return [float(value)]


@dataclass(frozen=True)
class ProfileValue:
    value: Any
    unit: str
    source: str
    note: str
    range: tuple[float, float] | None


@dataclass(frozen=True)
class PlantProfile:
    """A validated plant profile: ``values`` maps ``section.key`` to :class:`ProfileValue`
    (only the fields the file sets; the others are neutral)."""

    name: str
    path: str
    values: dict[str, ProfileValue]
    free: tuple[str, ...] = ()
    residuals: dict = field(default_factory=dict)

    @property
    def hash(self) -> str:
        """A short hash of what the plant uses (the values, not the notes): two profiles with
        the same hash make the same plant."""
        data = {k: v.value for k, v in sorted(self.values.items())}
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def get(self, dotted: str, default: Any = None) -> Any:
        v = self.values.get(dotted)
        return default if v is None else v.value

    def summary(self) -> dict:
        """Name, hash and path: what a result JSON records."""
        return {"name": self.name, "hash": self.hash, "path": self.path}

    def with_values(self, updates: dict[str, Any], source: str = "calibrated", note: str = "") -> "PlantProfile":
        """A copy with some values replaced (validated again)."""
        vals = dict(self.values)
        for k, x in updates.items():
            old = vals[k]
            vals[k] = ProfileValue(x, old.unit, source, note or old.note, old.range)
        return PlantProfile(self.name, self.path, vals, self.free, self.residuals)


# --------------------------------------------------------------------------- loading
def shipped_profiles() -> dict[str, Path]:
    """Name -> path of the profiles shipped with the project."""
    base = Path(str(resources.files("plant_emulator") / "data" / "profiles"))
    return {p.stem: p for p in sorted(base.glob("*.toml"))}


def load_profile(name_or_path: str | Path | None = None) -> PlantProfile:
    """A shipped profile by name (None: ``ideal``) or a profile file by path."""
    key = DEFAULT_PROFILE if name_or_path is None else str(name_or_path)
    shipped = shipped_profiles()
    if key in shipped:
        path = shipped[key]
    else:
        path = Path(key)
        if not path.is_file():
            raise ConfigError(
                f"plant profile {key!r}: neither a shipped profile ({', '.join(shipped)}) nor a file; "
                "give one of those names or the path of a profile TOML"
            )
    data = load_toml(path, "plant profile", "give a shipped profile name or the path of a profile TOML")
    return profile_from_dict(data, origin=str(path))


def profile_from_dict(data: dict[str, Any], origin: str = "<dict>") -> PlantProfile:
    """Validate a parsed profile (the structure of the TOML file)."""
    problems: list[str] = []
    values: dict[str, ProfileValue] = {}
    name = data.get("name", Path(origin).stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name or ""):
        problems.append("name: must be a non-empty string of letters, digits, '.', '_' or '-'")
        name = "unnamed"
    known_top = {"name", "description", "calibration"} | set(_SCHEMA)
    for key in data:
        if key not in known_top:
            problems.append(f"{key}: unknown section{suggest(key, known_top)}")
    for section, fields in _SCHEMA.items():
        table = data.get(section)
        if table is None:
            continue
        if not isinstance(table, dict):
            problems.append(f"[{section}]: must be a table")
            continue
        for key, entry in table.items():
            dotted = f"{section}.{key}"
            if key not in fields:
                problems.append(f"{dotted}: unknown field{suggest(key, fields)}")
                continue
            kind, unit, _neutral = fields[key]
            pv, err = _entry(dotted, kind, unit, entry)
            if err:
                problems.append(err)
            else:
                values[dotted] = pv
    free: tuple[str, ...] = ()
    residuals: dict = {}
    cal = data.get("calibration", {})
    if not isinstance(cal, dict):
        problems.append("[calibration]: must be a table")
        cal = {}
    for key in cal:
        if key not in ("free", "residuals", "note"):
            problems.append(f"calibration.{key}: unknown field{suggest(key, ('free', 'residuals', 'note'))}")
    raw_free = cal.get("free", [])
    if not isinstance(raw_free, list) or not all(isinstance(x, str) for x in raw_free):
        problems.append("calibration.free: must be a list of field names ('friction.coulomb_positive', ...)")
    else:
        for k in raw_free:
            pv = values.get(k)
            if pv is None:
                problems.append(f"calibration.free: {k!r} is not a value of this profile{suggest(k, values)}")
            elif pv.range is None:
                problems.append(f"calibration.free: {k} has no range = [lo, hi] to calibrate within")
            elif len(set(_flat(pv.value))) != 1:
                problems.append(f"calibration.free: {k} differs between joints; a free value must be one number")
        free = tuple(raw_free)
    if isinstance(cal.get("residuals"), dict):
        residuals = cal["residuals"]
    if problems:
        raise ConfigError(format_problems(f"plant profile {origin}", problems))
    return PlantProfile(name, origin, values, free, residuals)


def _entry(dotted: str, kind: str, unit: str, entry: Any) -> tuple[ProfileValue | None, str | None]:
    if not isinstance(entry, dict) or "value" not in entry:
        return None, f"{dotted}: must be an inline table {{ value = ..., unit = {unit!r}, source = ..., note = ... }}"
    extra = set(entry) - _ENTRY_KEYS
    if extra:
        return None, f"{dotted}: unknown keys {sorted(extra)} (allowed: {', '.join(sorted(_ENTRY_KEYS))})"
    src = entry.get("source")
    if src not in SOURCES:
        return None, f"{dotted}: source = {src!r}: must be one of {', '.join(SOURCES)}"
    if "unit" in entry and entry["unit"] != unit:
        return None, f"{dotted}: unit = {entry['unit']!r}, but this field is in {unit!r} (convert the value)"
    value, err = _check_value(kind, entry["value"])
    if err:
        return None, f"{dotted} = {entry['value']!r}: {err}"
    rng = None
    if "range" in entry:
        r = entry["range"]
        if not isinstance(r, list) or len(r) != 2 or not all(is_number(x) for x in r) or not r[0] < r[1]:
            return None, f"{dotted}: range = {r!r}: must be [low, high] with low < high"
        scalar_kind = "j_real" if kind in ("base4x2", "vec2", "real") else kind
        for bound in r:
            e = _check_scalar(scalar_kind, int(bound) if kind in ("j_int_pos", "int_nonneg", "int_pos") and float(bound).is_integer() else bound)
            if e:
                return None, f"{dotted}: range = {r!r}: its bound {bound} {e}"
        if not all(r[0] <= x <= r[1] for x in _flat(value)):
            return None, f"{dotted} = {entry['value']!r}: outside its range = {r!r}"
        rng = (float(r[0]), float(r[1]))
    note = entry.get("note", "")
    if not isinstance(note, str):
        return None, f"{dotted}: note must be a string"
    if kind == "int_nonneg" and dotted == "drive.extra_delay_periods" and value > MAX_DELAY_PERIODS:
        return None, f"{dotted} = {value}: at most {MAX_DELAY_PERIODS} periods"
    return ProfileValue(value, unit, src, note, rng), None


def profile_toml(profile: PlantProfile, header: str = "") -> str:
    """The profile as TOML (what ``edcal calibrate`` writes)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines.append(f"name = {json.dumps(profile.name)}")
    by_section: dict[str, list[str]] = {}
    for dotted, pv in profile.values.items():
        section, key = dotted.split(".", 1)
        parts = [f"value = {_toml_value(pv.value)}", f"unit = {json.dumps(pv.unit)}", f"source = {json.dumps(pv.source)}"]
        if pv.range is not None:
            parts.append(f"range = [{_num(pv.range[0])}, {_num(pv.range[1])}]")
        if pv.note:
            parts.append(f"note = {json.dumps(pv.note)}")
        by_section.setdefault(section, []).append(f"{key} = {{ {', '.join(parts)} }}")
    for section in _SCHEMA:
        if section in by_section:
            lines += ["", f"[{section}]", *by_section[section]]
    lines += ["", "[calibration]", f"free = [{', '.join(json.dumps(k) for k in profile.free)}]"]
    if profile.residuals:
        lines += ["", "[calibration.residuals]"]
        for k, v in profile.residuals.items():
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    return repr(int(x)) if isinstance(x, int) else repr(float(x))


def _toml_value(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return _num(v)


# --------------------------------------------------------------------------- kernel arrays
# Layout of the flat profile array the plant's kernels read. Flags first (0/1): a flag that is
# 0 leaves the kernels on the path they take without a profile, which is what keeps the
# ``ideal`` plant bit-identical. Then blocks of four (one value per joint).
PR_DYNAMICS_ON = 0  # friction, cogging, ripple or arm inertia differ from the description
PR_DRIVE_ON = 1  # torque gain, deadband or transport delay
PR_ENCODER_ON = 2  # resolution, interpolation error, noise or velocity filter
PR_DELAY = 3  # extra transport delay [SYNC periods]
_J = 4
PR_COULOMB_POS = _J
PR_COULOMB_NEG = PR_COULOMB_POS + 4
PR_VISCOUS = PR_COULOMB_NEG + 4
PR_STRIBECK_T = PR_VISCOUS + 4
PR_STRIBECK_V = PR_STRIBECK_T + 4
PR_SMOOTHING = PR_STRIBECK_V + 4
PR_COG_N = PR_SMOOTHING + 4
PR_COG_A = PR_COG_N + 4
PR_COG_PHASE = PR_COG_A + 4
PR_RIP_N = PR_COG_PHASE + 4
PR_RIP_F = PR_RIP_N + 4
PR_RIP_PHASE = PR_RIP_F + 4
PR_J_CRANK_GROUP = PR_RIP_PHASE + 4  # absolute [kg m^2]
PR_GAIN = PR_J_CRANK_GROUP + 4
PR_DEADBAND = PR_GAIN + 4
PR_ENC_RES = PR_DEADBAND + 4  # physical counts per revolution of the encoder
PR_ENC_LINES = PR_ENC_RES + 4
PR_ENC_IERR = PR_ENC_LINES + 4  # interpolation error, fraction of a line period
PR_ENC_NOISE = PR_ENC_IERR + 4  # standard deviation [reported counts]
PR_VEL_TC = PR_ENC_NOISE + 4  # velocity estimate filter [s]
PR_SIZE = PR_VEL_TC + 4

# The profile's own state in the plant (delay line, velocity filter).
PS_CURSOR = 0
PS_VEL = 1  # filtered velocity estimate (4) [counts/s]
PS_RING = 5  # MAX_DELAY_PERIODS x 4 commands [N m]
PS_SIZE = PS_RING + 4 * MAX_DELAY_PERIODS

_DYNAMICS_FIELDS = ("friction.", "cogging.", "ripple.", "model_error.arm_inertia")
_DRIVE_FIELDS = ("drive.extra_delay_periods", "drive.torque_gain", "drive.deadband")
_ENCODER_FIELDS = ("encoder.",)


def _set(arr: np.ndarray, at: int, value) -> None:
    arr[at : at + 4] = np.asarray(value, dtype=float)


def profile_arrays(profile: PlantProfile, desc, j_crank_group: float) -> np.ndarray:
    """The flat array (:data:`PR_SIZE`) of ``profile`` over ``desc``: fields the profile leaves
    out take the description's value (friction, encoder) or their neutral value."""
    pr = np.zeros(PR_SIZE)
    keys = profile.values.keys()
    pr[PR_DYNAMICS_ON] = float(any(k.startswith(_DYNAMICS_FIELDS) for k in keys))
    pr[PR_DRIVE_ON] = float(any(k.startswith(_DRIVE_FIELDS) for k in keys))
    pr[PR_ENCODER_ON] = float(any(k.startswith(_ENCODER_FIELDS) for k in keys))
    g = profile.get
    _set(pr, PR_COULOMB_POS, g("friction.coulomb_positive", [desc.coulomb_friction] * 4))
    _set(pr, PR_COULOMB_NEG, g("friction.coulomb_negative", [desc.coulomb_friction] * 4))
    _set(pr, PR_VISCOUS, g("friction.viscous", [desc.viscous_friction] * 4))
    _set(pr, PR_STRIBECK_T, g("friction.stribeck_torque", [0.0] * 4))
    _set(pr, PR_STRIBECK_V, g("friction.stribeck_velocity", [0.05] * 4))
    _set(pr, PR_SMOOTHING, g("friction.smoothing_velocity", [desc.friction_smoothing_velocity] * 4))
    _set(pr, PR_COG_N, g("cogging.periods_per_rev", [1] * 4))
    _set(pr, PR_COG_A, g("cogging.amplitude", [0.0] * 4))
    _set(pr, PR_COG_PHASE, g("cogging.phase", [0.0] * 4))
    _set(pr, PR_RIP_N, g("ripple.periods_per_rev", [1] * 4))
    _set(pr, PR_RIP_F, g("ripple.fraction", [0.0] * 4))
    _set(pr, PR_RIP_PHASE, g("ripple.phase", [0.0] * 4))
    _set(pr, PR_J_CRANK_GROUP, [j_crank_group * (1.0 + e) for e in g("model_error.arm_inertia", [0.0] * 4)])
    _set(pr, PR_GAIN, g("drive.torque_gain", [1.0] * 4))
    _set(pr, PR_DEADBAND, g("drive.deadband", [0.0] * 4))
    lines = g("encoder.lines", [desc.encoder_lines] * 4)
    quad = g("encoder.quadrature", [desc.encoder_quadrature] * 4)
    interp = g("encoder.interpolation", [desc.encoder_interpolation] * 4)
    _set(pr, PR_ENC_RES, [a * b * c for a, b, c in zip(lines, quad, interp)])
    _set(pr, PR_ENC_LINES, lines)
    _set(pr, PR_ENC_IERR, g("encoder.interpolation_error", [0.0] * 4))
    _set(pr, PR_ENC_NOISE, g("encoder.noise", [0.0] * 4))
    _set(pr, PR_VEL_TC, g("encoder.velocity_filter_time_constant", [0.0] * 4))
    pr[PR_DELAY] = float(g("drive.extra_delay_periods", 0))
    return pr


def overlay_geometry(profile: PlantProfile, desc) -> tuple[np.ndarray | None, dict]:
    """(base joints of the plant or None, {crank, coupler length}) with the profile's
    geometric errors; the controller keeps the description's."""
    base = None
    if "model_error.base_joints" in profile.values:
        base = np.asarray(desc.base_joints, dtype=float) + np.asarray(profile.get("model_error.base_joints"))
    lengths = {
        "crank_length": desc.crank_length + profile.get("model_error.crank_length", 0.0),
        "coupler_length": desc.coupler_length + profile.get("model_error.coupler_length", 0.0),
    }
    return base, lengths


def has_geometry_error(profile: PlantProfile) -> bool:
    return any(k.startswith(("model_error.base_joints", "model_error.crank_length", "model_error.coupler_length")) for k in profile.values)


def seed_of(profile: PlantProfile) -> int:
    """The encoder noise's seed (a MINSTD state must be in 1 .. 2^31 - 2)."""
    s = int(profile.get("encoder.seed", 1))
    return 1 + (s - 1) % 2147483646


def is_ideal(profile: PlantProfile) -> bool:
    return not profile.values


def describe_value(pv: ProfileValue) -> str:
    v = pv.value
    if isinstance(v, list) and v and not isinstance(v[0], list) and len(set(v)) == 1:
        v = v[0]
    return f"{v} {pv.unit}".strip() + f" ({pv.source})"
