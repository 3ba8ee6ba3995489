"""A bench plant: four independent joint inertias behind the plant interface.

The emulator drives any object with ``sync(target_torque_unm, enabled[, elapsed_s]) ->
feedback``, ``advance(elapsed_s)`` and ``time_s`` (see :mod:`plant_emulator.emulator`); like
the robot plant, this one also offers the two halves of ``sync`` (``sample``, ``apply``), so the
emulator sends the feedback of a SYNC before its bookkeeping. The
robot plant (:mod:`plant_emulator.plant`) couples the joints through the Dual-V's rigid-body
model; this one does not: each joint is a rotor inertia with viscous friction, a peak-torque
clamp and an encoder. It is what the bus tests and bus benchmarks run against, so their
results do not depend on the robot model, and its motion is easy to predict. Its solution is
exact over any interval, so real time (``elapsed_s > 0``, :meth:`BenchPlant.advance`) needs no
sub-steps; the velocity it reports is the true one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.units import TWO_PI, rad_to_counts


@dataclass(frozen=True)
class BenchRatings:
    """The drive ratings of the bench plant (the attributes of a robot description the
    drives' object dictionary takes, see :mod:`plant_emulator.drive.ratings`)."""

    peak_torque: float = 127.0
    continuous_torque: float = 22.0
    i2t_time: float = 2.0
    max_speed_rpm: float = 550.0
    counts_per_rev: int = 1_280_000


@dataclass
class BenchFeedback:
    position_counts: np.ndarray  # int64 (n,)
    velocity_counts_per_s: np.ndarray  # int64 (n,)
    torque_actual_nm: np.ndarray  # float64 (n,)
    torque_limited: np.ndarray  # bool (n,)


class BenchPlant:
    """``n`` decoupled joints: J q'' = tau - b q', integrated exactly between SYNCs."""

    def __init__(self, cycle_period_s: float = 1e-4, *, n: int = 4, inertia_kg_m2: float = 0.09833,
                 viscous_nm_s_per_rad: float = 0.02, peak_torque_nm: float = 127.0,
                 counts_per_rev: int = 1_280_000, initial_q_rad: np.ndarray | None = None,
                 continuous_torque_nm: float = 22.0, max_speed_rpm: float = 550.0):
        if cycle_period_s <= 0:
            raise ValueError(f"cycle period must be > 0 s, got {cycle_period_s}")
        self.cycle_period_s = cycle_period_s
        self.inertia = inertia_kg_m2
        self.viscous = viscous_nm_s_per_rad
        self.peak_torque_nm = peak_torque_nm
        self.counts_per_rev = counts_per_rev
        self.desc = BenchRatings(peak_torque_nm, continuous_torque_nm, 2.0, max_speed_rpm, counts_per_rev)
        self.q = np.zeros(n) if initial_q_rad is None else np.array(initial_q_rad, dtype=float)
        self.qd = np.zeros(n)
        self.torque = np.zeros(n)
        self.time_s = 0.0
        self.syncs = 0
        self._fb = BenchFeedback(np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n), np.zeros(n, bool))

    def sync(self, target_torque_unm: np.ndarray, enabled: np.ndarray, elapsed_s: float = 0.0) -> BenchFeedback:
        """Integrate one period (``elapsed_s`` 0, lock-step) or ``elapsed_s``, then apply the
        new torque and sample: :meth:`sample` then :meth:`apply`."""
        self.sample(elapsed_s)
        self.apply(target_torque_unm, enabled)
        return self._fb

    def sample(self, elapsed_s: float = 0.0) -> BenchFeedback:
        """The first half of :meth:`sync`: integrate up to this SYNC under the active torque and
        latch the encoders (position, velocity). ``torque_actual_nm`` and ``torque_limited``
        are those of :meth:`apply`: this plant has no torque lag, its torque actual is the
        command applied at the SYNC."""
        self._integrate(self.cycle_period_s if elapsed_s <= 0.0 else elapsed_s)
        self.syncs += 1
        fb = self._fb
        for i in range(len(self.q)):
            fb.position_counts[i] = rad_to_counts(float(self.q[i]), self.counts_per_rev, 0, 1)
            fb.velocity_counts_per_s[i] = round(float(self.qd[i]) * self.counts_per_rev / TWO_PI)
        return fb

    def apply(self, target_torque_unm: np.ndarray, enabled: np.ndarray) -> np.ndarray:
        """The second half of :meth:`sync`: the new torques, clamped to the peak; returns
        ``feedback.torque_limited``."""
        wanted = np.where(enabled, target_torque_unm * 1e-6, 0.0)
        self.torque = np.clip(wanted, -self.peak_torque_nm, self.peak_torque_nm)
        fb = self._fb
        fb.torque_limited[:] = np.abs(wanted) > self.peak_torque_nm
        fb.torque_actual_nm[:] = self.torque
        return fb.torque_limited

    def advance(self, elapsed_s: float) -> bool:
        """Real time, between SYNCs: integrate ``elapsed_s`` under the active torque."""
        if elapsed_s > 0.0:
            self._integrate(elapsed_s)
        return True

    def _integrate(self, dt: float) -> None:
        # Exact solution of J qd' = tau - b qd over dt with tau constant.
        a = self.viscous / self.inertia
        decay = math.exp(-a * dt)
        qd_inf = self.torque / self.viscous
        self.q += qd_inf * dt + (self.qd - qd_inf) * (1.0 - decay) / a
        self.qd = qd_inf + (self.qd - qd_inf) * decay
        self.time_s += dt
