"""Desired trajectories: point-to-point quintic motions (paper eq. 41-44) through a sequence
of poses (Table 2), mapped to the joints by IK and the inverse differential kinematics
(eq. 45-47), computed once before a run.

    X_d(t) = X0 + D nu(tau),  X_d_dot = D nu_dot,  X_d_ddot = D nu_ddot,   D = Xf - X0
    nu(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,  tau = (t - t0) / T               (eq. 44)

so velocity and acceleration are zero at every via point.

    q_d = IK(X_d),  q_d_dot = Jm X_d_dot,  q_d_ddot = Jm X_d_ddot + Jm_dot X_d_dot   (eq. 45-47)

A repeated sequence is periodic, so only one period is tabulated and sample k of the run is
row ``k % period_samples``: a run of any length costs the memory of one period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from dualv import kinematics as kin
from dualv.workspace import check_trajectory_samples, format_pose
from user_errors import KinematicsError

#: Table 2 of the paper: (x [mm], y [mm], alpha [deg]) via points, 0.25 s per segment,
#: starting from X0 = (0, 0, 0).
TABLE2_POINTS_MM_DEG = (
    (0.0, 0.0, 0.0),
    (40.0, 100.0, 0.0),
    (0.0, 0.0, 0.0),
    (-40.0, -100.0, 0.0),
    (0.0, 0.0, 0.0),
    (0.0, 0.0, 10.0),
    (0.0, 0.0, 0.0),
    (0.0, 0.0, -10.0),
    (0.0, 0.0, 0.0),
)
TABLE2_SEGMENT_S = 0.25


def mm_deg_to_si(p) -> np.ndarray:
    """(x mm, y mm, alpha deg) -> (x m, y m, alpha rad)."""
    return np.array([p[0] * 1e-3, p[1] * 1e-3, math.radians(p[2])])


@dataclass(frozen=True)
class Segment:
    """A point-to-point quintic from ``start`` to ``end`` (SI poses) in ``duration`` s."""

    start: np.ndarray
    end: np.ndarray
    duration: float


def table2_segments() -> list[Segment]:
    """The eight segments of Table 2."""
    pts = [mm_deg_to_si(p) for p in TABLE2_POINTS_MM_DEG]
    return [Segment(pts[i], pts[i + 1], TABLE2_SEGMENT_S) for i in range(len(pts) - 1)]


def quintic(tau: np.ndarray):
    """nu, d nu / d tau, d^2 nu / d tau^2 of eq. 44 for tau in [0, 1]."""
    t2 = tau * tau
    t3 = t2 * tau
    nu = 10.0 * t3 - 15.0 * t3 * tau + 6.0 * t3 * t2
    dnu = 30.0 * t2 - 60.0 * t3 + 30.0 * t2 * t2
    ddnu = 60.0 * tau - 180.0 * t2 + 120.0 * t3
    return nu, dnu, ddnu


def cartesian_samples(segments: list[Segment], t: np.ndarray):
    """X_d, X_d_dot, X_d_ddot (eq. 41-43, N x 3 each) of the segment sequence at times ``t``
    (s, from 0, within the total duration; the last sample may sit exactly at the end)."""
    ends = np.cumsum([s.duration for s in segments])
    starts = ends - np.array([s.duration for s in segments])
    # Robust segment lookup at via points: a time within 1e-12 s of a boundary belongs to the later segment.
    idx = np.searchsorted(ends, t + 1e-12, side="right")
    idx = np.minimum(idx, len(segments) - 1)
    pose = np.empty((len(t), 3))
    vel = np.empty((len(t), 3))
    acc = np.empty((len(t), 3))
    for j, seg in enumerate(segments):
        m = idx == j
        if not np.any(m):
            continue
        T = seg.duration
        tau = np.clip((t[m] - starts[j]) / T, 0.0, 1.0)
        nu, dnu, ddnu = quintic(tau)
        d = seg.end - seg.start
        pose[m] = seg.start + np.outer(nu, d)
        vel[m] = np.outer(dnu / T, d)
        acc[m] = np.outer(ddnu / (T * T), d)
    return pose, vel, acc


@njit(cache=True)
def _joint_space(geo, pose, pose_dot, pose_ddot, q, q_dot, q_ddot, jm, status, transmission):
    """IK / IDK for every sample (eq. 45-47)."""
    jm_dot = np.empty((4, 3))
    for n in range(pose.shape[0]):
        st = kin.ik(geo, pose[n], q[n])
        status[n] = st
        if st != kin.IK_OK:
            transmission[n] = 0.0
            for i in range(4):
                q[n, i] = np.nan
                q_dot[n, i] = np.nan
                q_ddot[n, i] = np.nan
            continue
        transmission[n] = kin.inverse_jacobian(geo, pose[n], q[n], jm[n])
        for i in range(4):
            q_dot[n, i] = jm[n, i, 0] * pose_dot[n, 0] + jm[n, i, 1] * pose_dot[n, 1] + jm[n, i, 2] * pose_dot[n, 2]
        kin.inverse_jacobian_dot(geo, pose[n], pose_dot[n], q[n], q_dot[n], jm_dot)
        for i in range(4):
            acc = 0.0
            for k in range(3):
                acc += jm[n, i, k] * pose_ddot[n, k] + jm_dot[i, k] * pose_dot[n, k]
            q_ddot[n, i] = acc


@dataclass(frozen=True)
class Trajectory:
    """Desired motion tabulated at the control rate.

    Row n holds sample n; for a periodic trajectory sample k of the run is row
    ``k % period_samples`` (see :meth:`row`). Poses in SI (m, m, rad)."""

    rate_hz: float
    n_samples: int  # samples in the run
    period_samples: int  # samples in one period (== n_samples when not periodic); rows tabulated = min(n_samples, period_samples)
    pose: np.ndarray  # (rows, 3)
    pose_dot: np.ndarray
    pose_ddot: np.ndarray
    q: np.ndarray  # (rows, 4)
    q_dot: np.ndarray
    q_ddot: np.ndarray
    jm: np.ndarray  # (rows, 4, 3)
    max_condition: float

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.rate_hz

    def row(self, k: int) -> int:
        """Table row of run sample ``k``."""
        return k % self.period_samples

    def time(self, k: int) -> float:
        return k / self.rate_hz


def _sample_times(n: int, rate_hz: float) -> np.ndarray:
    return np.arange(n, dtype=float) / rate_hz


def build_trajectory(
    desc,
    rate_hz: float,
    duration_s: float,
    segments: list[Segment] | None = None,
    repeat: bool = True,
    what: str = "trajectory",
) -> Trajectory:
    """Tabulate and validate a trajectory before anything moves.

    ``segments`` defaults to Table 2. With ``repeat`` the sequence is repeated for the whole
    duration (it must end where it starts); otherwise the last pose is held after the end.
    Raises :class:`KinematicsError` naming the time and pose of the first sample that leaves
    the workspace or comes near a singularity, or exceeds the drives' speed/acceleration.
    """
    if not rate_hz > 0 or not math.isfinite(rate_hz):
        raise KinematicsError(f"{what}: the control rate must be a positive number of Hz, got {rate_hz}")
    if not duration_s > 0 or not math.isfinite(duration_s):
        raise KinematicsError(f"{what}: the duration must be a positive number of seconds, got {duration_s}")
    segments = table2_segments() if segments is None else segments
    if not segments:
        raise KinematicsError(f"{what}: no segments")
    for j, s in enumerate(segments):
        if not s.duration > 0:
            raise KinematicsError(f"{what}: segment {j + 1} has a non-positive duration {s.duration} s")
    n_samples = int(round(duration_s * rate_hz))
    if n_samples < 1:
        raise KinematicsError(f"{what}: {duration_s} s at {rate_hz} Hz is less than one control cycle")
    period_s = float(sum(s.duration for s in segments))
    period_samples_f = period_s * rate_hz
    exact_period = abs(period_samples_f - round(period_samples_f)) < 1e-9 * max(1.0, period_samples_f)
    if repeat:
        if not np.allclose(segments[0].start, segments[-1].end, atol=1e-12):
            raise KinematicsError(f"{what}: a repeated sequence must end where it starts")
        if exact_period:
            rows = min(n_samples, int(round(period_samples_f)))
            period_rows = int(round(period_samples_f))
        else:
            rows = n_samples
            period_rows = n_samples
        t = _sample_times(rows, rate_hz)
        t_in_period = np.mod(t, period_s)
    else:
        rows = n_samples
        period_rows = n_samples
        t = _sample_times(rows, rate_hz)
        t_in_period = np.minimum(t, period_s)
    pose, pose_dot, pose_ddot = cartesian_samples(segments, t_in_period)
    q = np.empty((rows, 4))
    q_dot = np.empty((rows, 4))
    q_ddot = np.empty((rows, 4))
    jm = np.zeros((rows, 4, 3))
    status = np.empty(rows, dtype=np.int64)
    transmission = np.empty(rows)
    _joint_space(desc.geometry(), pose, pose_dot, pose_ddot, q, q_dot, q_ddot, jm, status, transmission)
    worst = check_trajectory_samples(desc, t, pose, status, jm, transmission, what=what)
    _check_drive_limits(desc, t, pose, q_dot, q_ddot, what)
    return Trajectory(
        rate_hz=float(rate_hz),
        n_samples=n_samples,
        period_samples=period_rows if repeat else n_samples,
        pose=pose,
        pose_dot=pose_dot,
        pose_ddot=pose_ddot,
        q=q,
        q_dot=q_dot,
        q_ddot=q_ddot,
        jm=jm,
        max_condition=worst,
    )


def _check_drive_limits(desc, t, pose, q_dot, q_ddot, what):
    speed = np.max(np.abs(q_dot), axis=1)
    bad = np.flatnonzero(speed > desc.max_speed)
    if bad.size:
        n = int(bad[0])
        raise KinematicsError(
            f"{what} at t = {t[n]:.4f} s, pose {format_pose(pose[n])}: a joint must turn at "
            f"{speed[n] * 60 / (2 * math.pi):.0f} rpm, above the drives' {desc.max_speed_rpm:.0f} rpm; slow the motion down"
        )
    accel = np.max(np.abs(q_ddot), axis=1)
    bad = np.flatnonzero(accel > desc.max_acceleration)
    if bad.size:
        n = int(bad[0])
        raise KinematicsError(
            f"{what} at t = {t[n]:.4f} s, pose {format_pose(pose[n])}: a joint must accelerate at "
            f"{accel[n]:.0f} rad/s^2, above the drives' {desc.max_acceleration:.0f} rad/s^2; slow the motion down"
        )


def point_to_point(start, end, duration_s: float) -> list[Segment]:
    """One quintic segment (e.g. the move from where the robot stands to the trajectory start)."""
    return [Segment(np.asarray(start, dtype=float), np.asarray(end, dtype=float), float(duration_s))]
