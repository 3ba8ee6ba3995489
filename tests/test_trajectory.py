"""Desired trajectories: the quintic law, the Table 2 sequence, IK/IDK consistency, refusals."""

import math

import numpy as np
import pytest

from dualv.description import load_description
from user_errors import KinematicsError
from dualv.trajectory import (
    TABLE2_POINTS_MM_DEG,
    Segment,
    build_trajectory,
    mm_deg_to_si,
    point_to_point,
    quintic,
)

DESC = load_description()
RATE = 10000.0


@pytest.fixture(scope="module")
def table2():
    return build_trajectory(DESC, RATE, 4.0)


def test_quintic_boundary_conditions():
    nu, dnu, ddnu = quintic(np.array([0.0, 1.0]))
    np.testing.assert_allclose(nu, [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(dnu, [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(ddnu, [0.0, 0.0], atol=1e-13)


def test_every_via_point_is_reached_at_rest(table2):
    per_segment = int(0.25 * RATE)
    for j, p in enumerate(TABLE2_POINTS_MM_DEG[:-1]):
        n = j * per_segment
        np.testing.assert_allclose(table2.pose[n], mm_deg_to_si(p), atol=1e-15)
        np.testing.assert_allclose(table2.pose_dot[n], 0.0, atol=1e-15)
        np.testing.assert_allclose(table2.pose_ddot[n], 0.0, atol=1e-12)
        np.testing.assert_allclose(table2.q_dot[n], 0.0, atol=1e-14)
        np.testing.assert_allclose(table2.q_ddot[n], 0.0, atol=1e-11)


def test_the_sequence_repeats_with_a_period_of_two_seconds(table2):
    assert table2.n_samples == 40000
    assert table2.period_samples == 20000
    assert table2.pose.shape == (20000, 3)
    assert table2.row(20000 + 123) == 123


def test_joint_derivatives_are_consistent_with_the_joint_positions(table2):
    dt = 1.0 / RATE
    fd_vel = (table2.q[2:] - table2.q[:-2]) / (2 * dt)
    np.testing.assert_allclose(table2.q_dot[1:-1], fd_vel, atol=1e-5)  # dt^2 jerk / 6 ~ 2e-6
    fd_acc = (table2.q_dot[2:] - table2.q_dot[:-2]) / (2 * dt)
    # the quintic's jerk jumps at via points: leave the samples next to them out
    keep = np.ones(len(fd_acc), dtype=bool)
    keep[int(0.25 * RATE) - 1 :: int(0.25 * RATE)] = False
    np.testing.assert_allclose(table2.q_ddot[1:-1][keep], fd_acc[keep], atol=2e-3)


def test_the_table2_trajectory_stays_well_conditioned(table2):
    assert table2.max_condition <= 2.75
    # peak joint speed and acceleration are far inside the drives' 550 rpm and 10000 rad/s^2
    assert np.max(np.abs(table2.q_dot)) < 3.0
    assert np.max(np.abs(table2.q_ddot)) < 40.0


def test_a_run_shorter_than_a_period_and_a_run_that_is_not_a_multiple():
    short = build_trajectory(DESC, RATE, 0.3)
    assert short.n_samples == 3000 and short.pose.shape[0] == 3000
    odd = build_trajectory(DESC, RATE, 3.3)
    assert odd.n_samples == 33000 and odd.row(32999) == 12999


def test_a_trajectory_leaving_the_workspace_is_refused_naming_time_and_pose():
    out = [Segment(np.zeros(3), np.array([0.1, 0.0, 0.0]), 1.0)]
    with pytest.raises(KinematicsError, match=r"trajectory at t = 0\.\d+ s: pose \(x=60\.\d+ mm"):
        build_trajectory(DESC, RATE, 1.0, segments=out, repeat=False)


def test_a_trajectory_near_a_singularity_is_refused():
    import dataclasses

    strict = dataclasses.replace(DESC, max_condition=2.45)
    with pytest.raises(KinematicsError, match=r"at t = .* singularity"):
        build_trajectory(strict, RATE, 2.0)


def test_a_trajectory_beyond_the_drive_limits_is_refused():
    fast = point_to_point(np.zeros(3), np.array([0.04, 0.1, 0.0]), 0.005)
    with pytest.raises(KinematicsError, match="rpm, above the drives' 550 rpm|rad/s\\^2, above the drives"):
        build_trajectory(DESC, RATE, 0.005, segments=fast, repeat=False)


def test_a_repeated_sequence_must_close():
    open_seq = [Segment(np.zeros(3), np.array([0.01, 0.0, 0.0]), 0.25)]
    with pytest.raises(KinematicsError, match="must end where it starts"):
        build_trajectory(DESC, RATE, 1.0, segments=open_seq)


def test_bad_rate_and_duration():
    with pytest.raises(KinematicsError, match="rate"):
        build_trajectory(DESC, 0.0, 1.0)
    with pytest.raises(KinematicsError, match="duration"):
        build_trajectory(DESC, RATE, -1.0)
    with pytest.raises(KinematicsError, match="less than one control cycle"):
        build_trajectory(DESC, RATE, 1e-6)
    assert math.isclose(build_trajectory(DESC, 1000.0, 0.5).duration_s, 0.5)
