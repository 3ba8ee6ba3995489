"""The robot description: a TOML file, validated once, turned into a frozen dataclass.

The default description ships as ``dualv/data/dualv_default.toml``; every command takes
``--robot PATH`` to use another. Each value in the file may be a plain value or an inline
table ``{ value = ..., unit = "...", source = "paper" | "assumed" | "derived", note = "..." }``;
the source of every value is kept (:attr:`RobotDescription.sources`) so reports can say which
numbers come from the paper and which are assumptions.

Validation collects every problem and reports them together, each naming the field, the value
and what is wrong (a negative mass, an unreachable or singular home pose, a misspelt key...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dualv import kinematics as kin
from dualv.tomlconfig import check, format_problems, get_table, kind_text, load_toml, suggest, unit_text, unwrap
from dualv.workspace import check_pose
from user_errors import ConfigError, KinematicsError

DEFAULT_DESCRIPTION = "dualv_default.toml"

SCENARIOS = ("nominal", "payload")


def default_description_path() -> Path:
    """Path of the description shipped with the project."""
    return Path(str(resources.files("dualv") / "data" / DEFAULT_DESCRIPTION))


# Schema: section -> key -> (kind, unit). kinds: "pos" (> 0), "nonneg" (>= 0), "frac" (0..1),
# "int_pos", "vec2", "vec3", "base4x2", "sign4", "range2", "str", "int4".
_SCHEMA: dict[str, dict[str, tuple[str, str]]] = {
    "geometry": {
        "crank_length": ("pos", "m"),
        "coupler_length": ("pos", "m"),
        "platform_length": ("pos", "m"),
        "base_joints": ("base4x2", "m"),
        "platform_end": ("sign4", ""),
        "elbow_signs": ("sign4", ""),
        "home_pose": ("vec3", "m, m, rad"),
    },
    "bodies.crank": {"mass": ("pos", "kg"), "inertia": ("nonneg", "kg m^2"), "com_fraction": ("frac", "")},
    "bodies.coupler": {"mass": ("pos", "kg"), "inertia": ("nonneg", "kg m^2"), "com_fraction": ("frac", "")},
    "bodies.platform": {"mass": ("pos", "kg"), "inertia": ("pos", "kg m^2")},
    "bodies.counter_mass": {"mass": ("nonneg", "kg"), "inertia": ("nonneg", "kg m^2"), "radius": ("nonneg", "m")},
    "bodies.actuator": {"rotor_inertia": ("nonneg", "kg m^2")},
    "mounting": {"orientation": ("str", ""), "gravity": ("nonneg", "m/s^2"), "gravity_direction": ("vec2", "")},
    "friction": {"coulomb": ("nonneg", "N m"), "viscous": ("nonneg", "N m s/rad"), "smoothing_velocity": ("pos", "rad/s")},
    "drive": {
        "peak_torque": ("pos", "N m"),
        "continuous_torque": ("pos", "N m"),
        "max_speed": ("pos", "rpm"),
        "max_acceleration": ("pos", "rad/s^2"),
        "torque_lag": ("nonneg", "s"),
        "i2t_time": ("pos", "s"),
    },
    "encoder": {"lines": ("int_pos", "lines/rev"), "quadrature": ("int_pos", ""), "interpolation": ("int_pos", "")},
    "workspace": {
        "x_range": ("range2", "m"),
        "y_range": ("range2", "m"),
        "alpha_range": ("range2", "rad"),
        "max_condition": ("pos", ""),
        "min_leg_transmission": ("frac", ""),
    },
    "scenarios.payload": {"mass": ("nonneg", "kg"), "inertia": ("nonneg", "kg m^2")},
    "joints": {"offset_counts": ("int4", "counts"), "direction": ("sign4", ""), "counts_per_rev": ("posint4", "counts/rev")},
}

#: Upper bounds of the plausible body values (field name -> (bound, unit)).
_PLAUSIBLE = {"mass": (1000.0, "kg"), "inertia": (100.0, "kg m^2"), "rotor_inertia": (100.0, "kg m^2"), "radius": (10.0, "m")}
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1

#: Fields a description may leave out, and what they default to.
_OPTIONAL = {"joints.counts_per_rev": "the [encoder] resolution for every joint"}


@dataclass(frozen=True)
class RobotDescription:
    """A validated Dual-V description. Lengths in m, masses in kg, inertias in kg m^2 about
    each body's centre of mass, angles in rad, torques in N m."""

    name: str
    path: str
    crank_length: float
    coupler_length: float
    platform_length: float
    base_joints: np.ndarray  # (4, 2)
    platform_end: np.ndarray  # (4,) -1 left end, +1 right end
    elbow_signs: np.ndarray  # (4,)
    home_pose: np.ndarray  # (3,)
    crank_mass: float
    crank_inertia: float
    crank_com_fraction: float
    coupler_mass: float
    coupler_inertia: float
    coupler_com_fraction: float
    platform_mass: float
    platform_inertia: float
    counter_mass: float
    counter_inertia: float
    counter_radius: float
    rotor_inertia: float
    vertical: bool
    gravity: float
    gravity_direction: np.ndarray  # (2,) unit vector in the plane of motion
    coulomb_friction: float
    viscous_friction: float
    friction_smoothing_velocity: float
    peak_torque: float
    continuous_torque: float
    max_speed_rpm: float
    max_acceleration: float
    torque_lag: float
    i2t_time: float
    encoder_lines: int
    encoder_quadrature: int
    encoder_interpolation: int
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    alpha_range: tuple[float, float]
    max_condition: float
    min_leg_transmission: float
    payload_mass: float
    payload_inertia: float
    joint_offset_counts: np.ndarray  # (4,) int
    joint_direction: np.ndarray  # (4,) int
    joint_counts_per_rev: np.ndarray = None  # (4,) int; None: the [encoder] resolution
    sources: dict[str, str] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.joint_counts_per_rev is None:
            object.__setattr__(self, "joint_counts_per_rev", np.full(4, self.counts_per_rev, dtype=np.int64))

    # ----------------------------------------------------------------- derived values
    @property
    def counts_per_rev(self) -> int:
        """Encoder counts per revolution (lines x quadrature x interpolation)."""
        return self.encoder_lines * self.encoder_quadrature * self.encoder_interpolation

    @property
    def max_speed(self) -> float:
        """Drive speed limit [rad/s]."""
        return self.max_speed_rpm * 2.0 * math.pi / 60.0

    def geometry(self) -> np.ndarray:
        """The flat geometry array the kinematics kernels take."""
        return kin.make_geometry(
            self.crank_length,
            self.coupler_length,
            self.platform_length,
            self.base_joints,
            self.platform_end,
            self.elbow_signs,
        )

    def crank_group_inertia(self) -> float:
        """Inertia about the joint axis of everything rigidly on the crank [kg m^2]:
        rotor + crank + counter-mass (parallel-axis theorem)."""
        l1 = self.crank_length
        return (
            self.rotor_inertia
            + self.crank_inertia
            + self.crank_mass * (self.crank_com_fraction * l1) ** 2
            + self.counter_inertia
            + self.counter_mass * self.counter_radius**2
        )

    def lumped_m_ta(self) -> float:
        """M_TA (paper eq. 39-40), per joint: the crank group plus half the coupler mass at
        the elbow [kg m^2]."""
        return self.crank_group_inertia() + 0.5 * self.coupler_mass * self.crank_length**2

    def lumped_theta(self, scenario: str = "nominal") -> np.ndarray:
        """theta_u = [m_tp, I_tp] (paper eq. 50) the estimates should reach: platform (plus
        payload) with half of each of the four couplers at the platform ends."""
        m_payload, i_payload = self.payload(scenario)
        half_couplers = 4.0 * 0.5 * self.coupler_mass
        m_tp = self.platform_mass + m_payload + half_couplers
        i_tp = self.platform_inertia + i_payload + half_couplers * (0.5 * self.platform_length) ** 2
        return np.array([m_tp, i_tp])

    def payload(self, scenario: str) -> tuple[float, float]:
        """(mass, inertia) added at the platform centre in ``scenario``."""
        if scenario == "nominal":
            return 0.0, 0.0
        if scenario == "payload":
            return self.payload_mass, self.payload_inertia
        raise ConfigError(f"unknown scenario {scenario!r}: choose one of {', '.join(SCENARIOS)}")

    def source_of(self, dotted_key: str) -> str:
        """Where a value comes from: 'paper', 'assumed', 'derived' or 'user'."""
        return self.sources.get(dotted_key, "user")


# --------------------------------------------------------------------------- loading
def load_description(path: str | Path | None = None) -> RobotDescription:
    """Load and validate a description file (the shipped default when ``path`` is None)."""
    p = Path(path) if path is not None else default_description_path()
    data = load_toml(p, "robot description", "give the path of a TOML description with --robot")
    return description_from_dict(data, origin=str(p))


def description_from_dict(data: dict[str, Any], origin: str = "<dict>") -> RobotDescription:
    """Validate a parsed description (the structure of the TOML file)."""
    problems: list[str] = []
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}

    name = data.get("name", Path(origin).stem)
    if not isinstance(name, str) or not name:
        problems.append("name: must be a non-empty string")
        name = "unnamed"

    known_top = {"name"} | {s.split(".")[0] for s in _SCHEMA}
    for key in data:
        if key not in known_top:
            problems.append(f"{key}: unknown section{suggest(key, known_top)}")

    for section, fields in _SCHEMA.items():
        table = get_table(data, section)
        if table is None:
            problems.append(f"[{section}]: missing section (it must define {', '.join(fields)})")
            continue
        if not isinstance(table, dict):
            problems.append(f"[{section}]: must be a table")
            continue
        for key in table:
            if key not in fields and not (section == "bodies" or section == "scenarios"):
                problems.append(f"{section}.{key}: unknown field{suggest(key, fields)}")
        for key, (kind, unit) in fields.items():
            dotted = f"{section}.{key}"
            if key not in table:
                if dotted not in _OPTIONAL:
                    problems.append(f"{dotted}: missing (expected {kind_text(kind)}{unit_text(unit)})")
                continue
            raw, src, err = unwrap(table[key])
            if err:
                problems.append(f"{dotted}: {err}")
                continue
            value, err = check(kind, raw, unit)
            if err:
                problems.append(f"{dotted} = {raw!r}: {err}")
                continue
            values[dotted] = value
            sources[dotted] = src
    for sub in ("bodies", "scenarios"):
        table = data.get(sub)
        if isinstance(table, dict):
            allowed = {s.split(".")[1] for s in _SCHEMA if s.startswith(sub + ".")}
            for key in table:
                if key not in allowed:
                    problems.append(f"{sub}.{key}: unknown table{suggest(key, allowed)}")

    if problems:
        raise ConfigError(format_problems(f"robot description {origin}", problems))

    v = values
    orientation = v["mounting.orientation"]
    if orientation not in ("horizontal", "vertical"):
        problems.append(f"mounting.orientation = {orientation!r}: must be 'horizontal' or 'vertical'")
    gdir = np.asarray(v["mounting.gravity_direction"], dtype=float)
    gnorm = float(np.hypot(gdir[0], gdir[1]))
    if gnorm == 0.0:
        problems.append("mounting.gravity_direction = [0, 0]: must be a non-zero direction in the plane")
        gnorm = 1.0
    if v["drive.continuous_torque"] > v["drive.peak_torque"]:
        problems.append(
            f"drive.continuous_torque = {v['drive.continuous_torque']}: larger than drive.peak_torque "
            f"= {v['drive.peak_torque']} N m"
        )
    # Plausibility bounds: beyond them a value is a unit slip (grams as kilograms, mm as m),
    # and the plant, the lumped model and the drive ratings built from it would be nonsense.
    for dotted in [k for k in v if k.startswith("bodies.") or k.startswith("scenarios.")]:
        bound = _PLAUSIBLE.get(dotted.rsplit(".", 1)[1])
        if bound is not None and v[dotted] > bound[0]:
            problems.append(f"{dotted} = {v[dotted]!r}: more than {bound[0]:g} {bound[1]}, no part of a robot of this size "
                            "weighs that: check the unit")
    offsets = v["joints.offset_counts"]
    if any(not _I32_MIN <= int(o) <= _I32_MAX for o in offsets):
        problems.append(f"joints.offset_counts = {list(offsets)}: each must fit the drives' 32-bit position "
                        f"(0x6064, INTEGER32: {_I32_MIN}..{_I32_MAX} counts)")
    for key in ("x_range", "y_range", "alpha_range"):
        lo, hi = v[f"workspace.{key}"]
        home_i = {"x_range": 0, "y_range": 1, "alpha_range": 2}[key]
        if not lo <= v["geometry.home_pose"][home_i] <= hi:
            problems.append(
                f"geometry.home_pose = {list(v['geometry.home_pose'])}: outside workspace.{key} = [{lo}, {hi}]"
            )
    if problems:
        raise ConfigError(format_problems(f"robot description {origin}", problems))

    desc = RobotDescription(
        name=name,
        path=origin,
        crank_length=v["geometry.crank_length"],
        coupler_length=v["geometry.coupler_length"],
        platform_length=v["geometry.platform_length"],
        base_joints=np.asarray(v["geometry.base_joints"], dtype=float),
        platform_end=np.asarray(v["geometry.platform_end"], dtype=float),
        elbow_signs=np.asarray(v["geometry.elbow_signs"], dtype=float),
        home_pose=np.asarray(v["geometry.home_pose"], dtype=float),
        crank_mass=v["bodies.crank.mass"],
        crank_inertia=v["bodies.crank.inertia"],
        crank_com_fraction=v["bodies.crank.com_fraction"],
        coupler_mass=v["bodies.coupler.mass"],
        coupler_inertia=v["bodies.coupler.inertia"],
        coupler_com_fraction=v["bodies.coupler.com_fraction"],
        platform_mass=v["bodies.platform.mass"],
        platform_inertia=v["bodies.platform.inertia"],
        counter_mass=v["bodies.counter_mass.mass"],
        counter_inertia=v["bodies.counter_mass.inertia"],
        counter_radius=v["bodies.counter_mass.radius"],
        rotor_inertia=v["bodies.actuator.rotor_inertia"],
        vertical=orientation == "vertical",
        gravity=v["mounting.gravity"],
        gravity_direction=gdir / gnorm,
        coulomb_friction=v["friction.coulomb"],
        viscous_friction=v["friction.viscous"],
        friction_smoothing_velocity=v["friction.smoothing_velocity"],
        peak_torque=v["drive.peak_torque"],
        continuous_torque=v["drive.continuous_torque"],
        max_speed_rpm=v["drive.max_speed"],
        max_acceleration=v["drive.max_acceleration"],
        torque_lag=v["drive.torque_lag"],
        i2t_time=v["drive.i2t_time"],
        encoder_lines=v["encoder.lines"],
        encoder_quadrature=v["encoder.quadrature"],
        encoder_interpolation=v["encoder.interpolation"],
        x_range=tuple(v["workspace.x_range"]),
        y_range=tuple(v["workspace.y_range"]),
        alpha_range=tuple(v["workspace.alpha_range"]),
        max_condition=v["workspace.max_condition"],
        min_leg_transmission=v["workspace.min_leg_transmission"],
        payload_mass=v["scenarios.payload.mass"],
        payload_inertia=v["scenarios.payload.inertia"],
        joint_offset_counts=np.asarray(v["joints.offset_counts"], dtype=np.int64),
        joint_direction=np.asarray(v["joints.direction"], dtype=np.int64),
        joint_counts_per_rev=np.asarray(v["joints.counts_per_rev"], dtype=np.int64) if "joints.counts_per_rev" in v else None,
        sources=sources,
    )

    # The home pose must be reachable and well away from any singularity.
    try:
        check_pose(desc, desc.home_pose, what="geometry.home_pose")
    except KinematicsError as exc:
        raise ConfigError(format_problems(f"robot description {origin}", [str(exc)])) from None
    return desc


