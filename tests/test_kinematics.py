"""Kinematics: IK, Jm and its derivative against finite differences, FK(IK(X)) = X, and the
reachability and conditioning checks."""

import math

import numpy as np
import pytest

from dualv import kinematics as kin
from dualv.description import load_description
from user_errors import KinematicsError
from dualv.workspace import check_pose

DESC = load_description()
GEO = DESC.geometry()


def ik(pose):
    q = np.empty(4)
    assert kin.ik(GEO, np.asarray(pose, dtype=float), q) == kin.IK_OK
    return q


def jm(pose):
    pose = np.asarray(pose, dtype=float)
    out = np.empty((4, 3))
    kin.inverse_jacobian(GEO, pose, ik(pose), out)
    return out


def workspace_poses(n=60, seed=1):
    rng = np.random.default_rng(seed)
    lo = np.array([-0.04, -0.1, math.radians(-10)])
    hi = -lo
    return lo + (hi - lo) * rng.random((n, 3))


def test_home_joint_angles_are_the_documented_ones():
    # docs/robot.md, geometry
    q = ik(DESC.home_pose)
    np.testing.assert_allclose(np.degrees(q), [-112.78, 112.78, -67.22, 67.22], atol=0.005)


def test_ik_closes_every_leg():
    for pose in workspace_poses():
        q = ik(pose)
        for i in range(4):
            a = GEO[kin.GEO_BASE + 2 * i : kin.GEO_BASE + 2 * i + 2]
            b = a + DESC.crank_length * np.array([math.cos(q[i]), math.sin(q[i])])
            s = GEO[kin.GEO_END + i]
            p = pose[:2] + s * DESC.platform_length / 2 * np.array([math.cos(pose[2]), math.sin(pose[2])])
            assert abs(np.linalg.norm(p - b) - DESC.coupler_length) < 1e-14


def test_inverse_jacobian_matches_finite_differences_of_ik():
    h = 1e-6
    for pose in workspace_poses():
        fd = np.empty((4, 3))
        for k in range(3):
            dp = np.zeros(3)
            dp[k] = h
            fd[:, k] = (ik(pose + dp) - ik(pose - dp)) / (2 * h)
        np.testing.assert_allclose(jm(pose), fd, rtol=1e-7, atol=1e-7)


def test_inverse_jacobian_derivative_matches_finite_differences():
    rng = np.random.default_rng(7)
    h = 1e-6
    for pose in workspace_poses(30):
        pose_dot = rng.normal(size=3) * np.array([0.5, 0.5, 3.0])
        q = ik(pose)
        q_dot = jm(pose) @ pose_dot
        jd = np.empty((4, 3))
        kin.inverse_jacobian_dot(GEO, pose, pose_dot, q, q_dot, jd)
        fd = (jm(pose + h * pose_dot) - jm(pose - h * pose_dot)) / (2 * h)
        np.testing.assert_allclose(jd, fd, rtol=1e-6, atol=1e-6)
        # and q_ddot = Jm X_ddot + Jm_dot X_dot (eq. 47) against the second difference of IK along a path
        pose_ddot = rng.normal(size=3)

        def q_at(t):
            return ik(pose + pose_dot * t + 0.5 * pose_ddot * t * t)

        hh = 1e-4
        q_ddot_fd = (q_at(hh) - 2 * q_at(0.0) + q_at(-hh)) / hh**2
        np.testing.assert_allclose(jm(pose) @ pose_ddot + jd @ pose_dot, q_ddot_fd, rtol=1e-4, atol=1e-4)


def fk(q, guess, tol=1e-13, max_iter=30):
    out = np.empty(3)
    it = kin.forward_kinematics(GEO, np.asarray(q, float), np.asarray(guess, float), out, tol, max_iter, np.empty(4), np.empty((4, 3)), np.empty(3), np.empty(4))
    return it, out


def test_forward_kinematics_round_trip_to_machine_precision_over_the_workspace():
    rng = np.random.default_rng(3)
    worst = 0.0
    for pose in workspace_poses(200, seed=11):
        guess = pose + rng.normal(size=3) * np.array([2e-3, 2e-3, 1e-2])  # a nearby guess
        it, out = fk(ik(pose), guess)
        assert 0 < it <= 8
        worst = max(worst, float(np.max(np.abs(out - pose))))
    assert worst < 1e-14  # machine precision for poses of ~0.1 m


def test_forward_kinematics_of_quantized_joints_is_a_least_squares_fit():
    cpr = DESC.counts_per_rev
    for pose in workspace_poses(20):
        q = np.floor(ik(pose) * cpr / (2 * np.pi)) * 2 * np.pi / cpr
        it, out = fk(q, pose)
        assert it > 0
        # the pose error of a count is a few micrometres
        assert np.max(np.abs(out[:2] - pose[:2])) < 5e-6
        # at the solution the residual is orthogonal to the columns of Jm (normal equations)
        res = q - ik(out)
        assert np.max(np.abs(jm(out).T @ res)) < 1e-12


def test_forward_kinematics_says_when_it_does_not_converge():
    q = ik([0.0, 0.0, 0.0])
    # one iteration allowed: cannot reach the tolerance from 5 mm away
    it, _ = fk(q, [0.005, 0.0, 0.0], max_iter=1)
    assert it == -3
    # a guess outside the reachable workspace: IK fails inside the solve
    it, _ = fk(q, [1.0, 0.0, 0.0])
    assert it == -1


def test_conditioning_over_the_table2_workspace_is_as_documented():
    # docs/robot.md: cond <= 2.75 over x +/- 40 mm, y +/- 100 mm, alpha +/- 10 deg
    worst = 0.0
    for x in np.linspace(-0.04, 0.04, 9):
        for y in np.linspace(-0.1, 0.1, 11):
            for a in np.radians(np.linspace(-10, 10, 9)):
                worst = max(worst, check_pose(DESC, [x, y, a]).condition)
    assert 2.0 < worst <= 2.75


def test_check_pose_refuses_with_a_clear_reason():
    with pytest.raises(KinematicsError, match=r"outside the workspace: x must be within \[-60, 60\] mm"):
        check_pose(DESC, [0.2, 0.0, 0.0])
    with pytest.raises(KinematicsError, match="alpha must be within"):
        check_pose(DESC, [0.0, 0.0, math.radians(40)])
    with pytest.raises(KinematicsError, match="three finite numbers"):
        check_pose(DESC, [0.0, float("nan"), 0.0])


def test_unreachable_and_singular_poses_are_named():
    import dataclasses

    wide = dataclasses.replace(DESC, x_range=(-1.0, 1.0), y_range=(-1.0, 1.0), alpha_range=(-3.0, 3.0))
    with pytest.raises(KinematicsError, match="unreachable: leg"):
        check_pose(wide, [0.6, 0.0, 0.0])
    # far to the right the left legs stretch toward their serial singularity (crank and coupler aligned)
    with pytest.raises(KinematicsError, match=r"serial singularity.*\|sin\| = 0\.1"):
        check_pose(wide, [0.272, 0.0, 0.0])
    # a bound on the conditioning tighter than the home pose's 2.40 refuses it as near-parallel-singular
    strict = dataclasses.replace(DESC, max_condition=2.0)
    with pytest.raises(KinematicsError, match=r"parallel singularity: cond\(Jm\) = 2\.40 > workspace.max_condition = 2\.0"):
        check_pose(strict, [0.0, 0.0, 0.0])
