"""Unit conversions between the bus (integer counts, counts/s, micro N m) and SI.

These are the *only* conversions used on both sides of the bus and in the in-process
simulation, so a lock-step run over CAN and an in-process run quantize identically. They are
numba kernels (callable from Python and from other kernels) so every path runs the same
machine code.

Conventions (``docs/bus-protocol.md``, sections 1 and 2), per joint with ``direction`` in {-1, +1}:

- position actual 0x6064, i32 counts:  counts = offset + direction * floor(q * cpr / 2 pi)
  (an incremental count floors);  q = direction * (counts - offset) * 2 pi / cpr
- velocity actual 0x606C, i32 counts/s:  q_dot = direction * v * 2 pi / cpr
- target torque (manufacturer object 0x2071), i32 micro N m, on the drive axis:
  wire = round(direction * torque * 1e6), saturated to i32.
- standard target torque 0x6071, i16 per mille of the rated torque 0x6076 [mN m]:
  per mille = round(micro N m / rated), saturated to +/- the drive's max torque 0x6072 [per
  mille]; the drive applies per mille x rated [micro N m] (the quantum: rated / 1000 N m).
"""

from __future__ import annotations

import math

from numba import njit

TWO_PI = 2.0 * math.pi
MICRO = 1e-6
I32_MIN = -(2**31)
I32_MAX = 2**31 - 1


@njit(cache=True)
def counts_to_rad(counts, counts_per_rev, offset, direction):
    """Joint angle [rad] from an encoder position [counts]."""
    return direction * (counts - offset) * (TWO_PI / counts_per_rev)


@njit(cache=True)
def counts_per_s_to_rad_per_s(counts_per_s, counts_per_rev, direction):
    """Joint velocity [rad/s] from a velocity [counts/s]."""
    return direction * counts_per_s * (TWO_PI / counts_per_rev)


@njit(cache=True)
def rad_to_counts(q, counts_per_rev, offset, direction):
    """Encoder reading [counts] of a joint at angle ``q`` [rad]."""
    return offset + direction * int(math.floor(q * (counts_per_rev / TWO_PI)))


@njit(cache=True)
def nm_to_micro_nm(torque_nm):
    """Wire value [micro N m] of a torque [N m]: rounded to nearest (ties to even), i32-saturated, NaN -> 0."""
    v = torque_nm * 1e6
    if v != v:  # NaN: never put garbage on the wire; the controller reports it separately
        return 0
    if v >= I32_MAX:
        return I32_MAX
    if v <= I32_MIN:
        return I32_MIN
    return round(v)


@njit(cache=True)
def micro_nm_to_nm(torque_unm):
    """Torque [N m] from its wire value [micro N m]."""
    return torque_unm * MICRO


@njit(cache=True)
def feedback_to_joint(position_counts, velocity_counts, counts_per_rev, offsets, directions, q_out, q_dot_out):
    """Joint positions/velocities [rad, rad/s] of all joints from drive feedback (arrays;
    ``counts_per_rev`` per joint)."""
    for i in range(position_counts.shape[0]):
        q_out[i] = counts_to_rad(position_counts[i], counts_per_rev[i], offsets[i], directions[i])
        q_dot_out[i] = counts_per_s_to_rad_per_s(velocity_counts[i], counts_per_rev[i], directions[i])


@njit(cache=True)
def joint_torque_to_wire(torque_nm, directions, out_unm):
    """Drive-axis wire torques [micro N m] (int64 array) of joint torques [N m]."""
    for i in range(torque_nm.shape[0]):
        out_unm[i] = nm_to_micro_nm(directions[i] * torque_nm[i])



@njit(cache=True)
def micro_nm_to_per_mille(torque_unm, rated_mnm, max_per_mille):
    """Standard target torque 0x6071 [per mille of the rated torque ``rated_mnm``] of a torque
    [micro N m]: rounded to nearest (ties to even), saturated to +/- ``max_per_mille``."""
    v = round(torque_unm / rated_mnm)
    if v > max_per_mille:
        return max_per_mille
    if v < -max_per_mille:
        return -max_per_mille
    return v


@njit(cache=True)
def joint_torque_to_per_mille_wire(torque_nm, directions, rated_mnm, max_per_mille, out_unm):
    """Drive-axis torques [micro N m] a drive commanded in per mille of its rated torque applies
    (0x6071 x 0x6076), of joint torques [N m]: the quantization of the standard torque object."""
    for i in range(torque_nm.shape[0]):
        unm = nm_to_micro_nm(directions[i] * torque_nm[i])
        out_unm[i] = micro_nm_to_per_mille(unm, rated_mnm[i], max_per_mille[i]) * rated_mnm[i]
