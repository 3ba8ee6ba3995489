"""Reachability and conditioning of a pose, and of a whole trajectory.

A pose is accepted when it lies inside the workspace bounds of the description, every leg
reaches its platform end, no leg is near its serial singularity (|sin| of the crank-coupler
angle >= ``min_leg_transmission``) and the mechanism is far from a parallel singularity
(cond(Jm diag(1, 1, 2/l_p)) <= ``max_condition``). A trajectory is refused before anything
moves at the first sample that breaks one of these, naming the time and the pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dualv import kinematics as kin
from user_errors import KinematicsError


@dataclass(frozen=True)
class PoseCheck:
    """What the checks found at one pose."""

    q: np.ndarray  # (4,) joint angles [rad]
    jm: np.ndarray  # (4, 3)
    condition: float
    min_transmission: float


def format_pose(pose) -> str:
    """A pose as a person reads it: x, y in mm and alpha in degrees."""
    return f"(x={pose[0] * 1e3:.3f} mm, y={pose[1] * 1e3:.3f} mm, alpha={math.degrees(pose[2]):.3f} deg)"


def check_pose(desc, pose, what: str = "pose") -> PoseCheck:
    """Validate one pose; raises :class:`KinematicsError` saying what is wrong."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise KinematicsError(f"{what}: a pose is three finite numbers (x [m], y [m], alpha [rad]); got {pose!r}")
    bounds = (("x", desc.x_range, 1e3, "mm"), ("y", desc.y_range, 1e3, "mm"), ("alpha", desc.alpha_range, 180 / math.pi, "deg"))
    for k, (name, (lo, hi), scale, unit) in enumerate(bounds):
        if not lo <= pose[k] <= hi:
            raise KinematicsError(
                f"{what} {format_pose(pose)} is outside the workspace: {name} must be within "
                f"[{lo * scale:g}, {hi * scale:g}] {unit} (workspace.{name}_range of {desc.name})"
            )
    geo = desc.geometry()
    q = np.empty(4)
    status = kin.ik(geo, pose, q)
    if status != kin.IK_OK:
        leg = status - kin.IK_UNREACHABLE_BASE + 1
        raise KinematicsError(f"{what} {format_pose(pose)} is unreachable: leg {leg} cannot reach its platform end")
    jm = np.empty((4, 3))
    transmission = kin.inverse_jacobian(geo, pose, q, jm)
    if transmission < desc.min_leg_transmission:
        raise KinematicsError(
            f"{what} {format_pose(pose)} is too close to a serial singularity: a crank and its coupler are "
            f"nearly aligned (|sin| = {transmission:.3f} < workspace.min_leg_transmission = {desc.min_leg_transmission})"
        )
    cond = float(kin.condition_number(jm, 0.5 * desc.platform_length))
    if not cond <= desc.max_condition:
        raise KinematicsError(
            f"{what} {format_pose(pose)} is too close to a parallel singularity: cond(Jm) = {cond:.2f} > "
            f"workspace.max_condition = {desc.max_condition}"
        )
    return PoseCheck(q=q, jm=jm, condition=cond, min_transmission=float(transmission))


def check_trajectory_samples(desc, t, pose, q_status, jm, transmission, what: str = "trajectory") -> float:
    """Validate every sample of a trajectory (arrays over N samples).

    ``q_status`` holds the IK status of each sample, ``transmission`` the smallest leg
    transmission. Returns the worst condition number. Raises at the first bad sample.
    """
    lo = np.array([desc.x_range[0], desc.y_range[0], desc.alpha_range[0]])
    hi = np.array([desc.x_range[1], desc.y_range[1], desc.alpha_range[1]])
    outside = np.any((pose < lo) | (pose > hi), axis=1)
    unreachable = q_status != kin.IK_OK
    bad = outside | unreachable
    first = _first(bad)
    if first is not None:
        # check_pose words the precise reason
        check_pose(desc, pose[first], what=f"{what} at t = {t[first]:.4f} s: pose")
        raise KinematicsError(f"{what} at t = {t[first]:.4f} s leaves the workspace at {format_pose(pose[first])}")
    serial = transmission < desc.min_leg_transmission
    cond = kin.condition_number(jm, 0.5 * desc.platform_length)
    parallel = ~(cond <= desc.max_condition)
    first = _first(serial | parallel)
    if first is not None:
        check_pose(desc, pose[first], what=f"{what} at t = {t[first]:.4f} s: pose")
        raise KinematicsError(f"{what} at t = {t[first]:.4f} s comes near a singularity at {format_pose(pose[first])}")
    return float(np.max(cond)) if len(cond) else 0.0


def _first(mask: np.ndarray):
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None
