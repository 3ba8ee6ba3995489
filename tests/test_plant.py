"""The full rigid-body plant: energy, power balance, Lagrange consistency, drive pipeline,
encoders, and how far the controller's lumped model is from it."""

import dataclasses
import math

import numpy as np
import pytest

from dualv.description import load_description
from dualv.trajectory import build_trajectory
from plant_emulator import dynamics as dyn
from plant_emulator.identification import effective_platform_parameters
from plant_emulator.plant import Plant

DESC = load_description()
GEO = DESC.geometry()
PERIOD = 1e-4
OFF = np.zeros(4, dtype=bool)
ON = np.ones(4, dtype=bool)


def unm(torque_nm):
    return np.round(np.asarray(torque_nm) * 1e6).astype(np.int64)


def moving_plant(**kw):
    return Plant(DESC, friction=False, initial_pose=[0.01, 0.02, 0.05], initial_pose_dot=[0.03, -0.05, 0.2], **kw)


def test_energy_is_conserved_without_torque_and_friction():
    p = moving_plant()
    e0 = p.energy()
    zero = np.zeros(4, dtype=np.int64)
    for _ in range(10001):  # 1 s of motion at 10 kHz
        p.sync(zero, OFF)
    assert p.time_s == pytest.approx(1.0)
    assert not p.failed
    assert abs(p.energy() - e0) / e0 < 1e-8
    # it did move: 3 cm and 0.2 rad in a second
    assert np.linalg.norm(p.pose[:2] - [0.01, 0.02]) > 0.02


def test_energy_is_conserved_under_gravity_when_mounted_vertically():
    vertical = dataclasses.replace(DESC, vertical=True)
    p = Plant(vertical, friction=False, initial_pose=[0.0, 0.0, 0.0])
    e0 = p.energy()
    zero = np.zeros(4, dtype=np.int64)
    for _ in range(2001):
        p.sync(zero, OFF)
    # the platform falls (the counter-masses balance the cranks and half the couplers only)
    assert p.pose[1] < -1e-3
    # potential energy turned into kinetic energy, the sum stays
    assert abs(p.energy() - e0) < 1e-8 * (abs(e0) + 1.0)


def test_power_balance_dE_dt_equals_torque_times_joint_speed():
    lagless = dataclasses.replace(DESC, torque_lag=0.0)
    p = Plant(lagless, friction=False)
    rng = np.random.default_rng(5)
    work = 0.0
    e0 = p.energy()
    torque = np.zeros(4)
    q_prev = p.joint_positions()
    applied_prev = np.zeros(4)  # the torque in force over the step that ends at this sample
    for k in range(5000):
        if k % 50 == 0:
            torque = rng.normal(size=4) * 2.0
        wire = unm(torque)
        applied = wire * 1e-6  # what the drive applies from this SYNC on
        p.sync(wire, ON)
        q = p.joint_positions()
        work += float(applied_prev @ (q - q_prev))  # constant torque over the step: W = Gamma . dq
        q_prev = q
        applied_prev = applied
    gained = p.energy() - e0
    assert gained > 1e-3
    assert abs(gained - work) / abs(work) < 1e-7


def test_kane_equations_match_the_lagrangian_of_the_same_mass_matrix():
    """h from Kane's method equals M_dot X_dot - 1/2 d(X_dot^T M X_dot)/dX (Christoffel terms),
    with M and its derivatives taken by finite differences: an independent check of the
    velocity terms."""
    pp = dyn.plant_parameters(DESC, friction=False, gravity=False)
    rng = np.random.default_rng(2)

    def mass_and_h(pose, pose_dot):
        m = np.empty((3, 3))
        f = np.empty(3)
        dyn.mass_matrix_and_forces(GEO, pp, np.asarray(pose, float), np.asarray(pose_dot, float), np.zeros(4), m, f, np.empty(4), np.empty(4))
        return m, -f

    for _ in range(10):
        pose = np.array([0.04, 0.1, 0.17]) * (2 * rng.random(3) - 1)
        pose_dot = rng.normal(size=3) * np.array([0.3, 0.3, 2.0])
        m, h = mass_and_h(pose, pose_dot)
        assert np.allclose(m, m.T) and np.all(np.linalg.eigvalsh(m) > 0)
        eps = 1e-6
        m_dot = (mass_and_h(pose + eps * pose_dot, pose_dot)[0] - mass_and_h(pose - eps * pose_dot, pose_dot)[0]) / (2 * eps)
        grad = np.empty(3)
        for k in range(3):
            d = np.zeros(3)
            d[k] = eps
            tp = pose_dot @ mass_and_h(pose + d, pose_dot)[0] @ pose_dot
            tm = pose_dot @ mass_and_h(pose - d, pose_dot)[0] @ pose_dot
            grad[k] = (tp - tm) / (2 * eps)
        h_lagrange = m_dot @ pose_dot - 0.5 * grad
        np.testing.assert_allclose(h, h_lagrange, rtol=1e-6, atol=1e-8)


def test_the_mass_matrix_includes_every_body():
    """At rest the inertia felt along x is the platform plus what the legs add; removing the
    couplers' and cranks' inertia leaves exactly the platform."""
    pp = dyn.plant_parameters(DESC, gravity=False)
    m = np.empty((3, 3))
    f = np.empty(3)
    dyn.mass_matrix_and_forces(GEO, pp, DESC.home_pose, np.zeros(3), np.zeros(4), m, f, np.empty(4), np.empty(4))
    bare = pp.copy()
    bare[dyn.PP_J_CRANK_GROUP] = 0.0
    bare[dyn.PP_M_COUPLER] = 0.0
    bare[dyn.PP_I_COUPLER] = 0.0
    mb = np.empty((3, 3))
    dyn.mass_matrix_and_forces(GEO, bare, DESC.home_pose, np.zeros(3), np.zeros(4), mb, f, np.empty(4), np.empty(4))
    np.testing.assert_allclose(mb, np.diag([DESC.platform_mass, DESC.platform_mass, DESC.platform_inertia]), atol=1e-15)
    assert m[0, 0] > 5 * DESC.platform_mass  # the cranks and counter-masses dominate


def test_the_lumped_model_differs_from_the_full_one_by_the_couplers_rotation():
    """Recorded: along the Table 2 trajectory the best lumped platform parameters for the full
    model are m_tp = 1.880 kg (lumped 2.111, -10.9 %) and I_tp = 0.01400 kg m^2 (lumped
    0.016865, -17.0 %); the lumped fit leaves 4.3 % of the platform force unexplained. The
    lumped model puts half of each coupler at each end, which overstates its rotational
    inertia by m_co l^2 / 4 - I_co = 0.0055 kg m^2 per coupler. With couplers whose inertia
    is m l^2 / 4 the two models agree."""
    traj = build_trajectory(DESC, 10000.0, 2.0)
    fit = effective_platform_parameters(DESC, traj)
    assert fit["theta_effective"] == pytest.approx([1.8804, 0.014005], rel=1e-3)
    assert fit["relative_difference"] == pytest.approx([-0.1092, -0.1696], abs=2e-3)
    assert 0.03 < fit["unexplained_fraction"] < 0.06
    payload = effective_platform_parameters(DESC, traj, "payload")
    # the payload sits at the platform centre: the lumped model describes it exactly
    assert np.subtract(payload["theta_effective"], fit["theta_effective"]) == pytest.approx([4.0, 0.025], rel=1e-9)
    point_couplers = dataclasses.replace(DESC, coupler_inertia=DESC.coupler_mass * DESC.coupler_length**2 / 4)
    exact = effective_platform_parameters(point_couplers, traj)
    assert exact["relative_difference"] == pytest.approx([0.0, 0.0], abs=2e-3)


def test_peak_torque_clamp_and_disabled_drives():
    p = Plant(DESC)
    fb = p.sync(unm([200.0, -200.0, 10.0, 0.0]), ON)
    assert list(fb.torque_limited) == [True, True, False, False]
    np.testing.assert_allclose(p.state[10:14], [127.0, -127.0, 10.0, 0.0])
    p.sync(unm([50.0, 50.0, 50.0, 50.0]), OFF)
    np.testing.assert_allclose(p.state[10:14], 0.0)


def test_i2t_folds_back_to_the_continuous_torque():
    p = Plant(DESC)
    # alternate the sign every cycle: full peak current, negligible motion
    limit_seen_at = None
    for k in range(30000):
        sign = 1.0 if k % 2 == 0 else -1.0
        fb = p.sync(unm([sign * 127.0] * 4), ON)
        if fb.torque_limited[0] and limit_seen_at is None:
            limit_seen_at = k * PERIOD
    assert limit_seen_at == pytest.approx(DESC.i2t_time, rel=0.01)
    assert abs(p.state[10]) == pytest.approx(DESC.continuous_torque)


def test_torque_lag_is_first_order():
    p = Plant(DESC)
    p.sync(unm([10.0, 0, 0, 0]), ON)  # applied from this SYNC on
    p.sync(unm([10.0, 0, 0, 0]), ON)  # one period later
    expected = 10.0 * (1 - math.exp(-PERIOD / DESC.torque_lag))
    assert p.feedback.torque_actual_nm[0] == pytest.approx(expected, rel=1e-12)


def test_encoder_counts_and_velocity_estimate():
    p = moving_plant()
    zero = np.zeros(4, dtype=np.int64)
    fb = p.sync(zero, OFF)
    q = p.joint_positions()
    cpr = DESC.counts_per_rev
    np.testing.assert_array_equal(fb.position_counts, np.floor(q * cpr / (2 * np.pi)).astype(np.int64))
    assert list(fb.velocity_counts_per_s) == [0, 0, 0, 0]  # no previous sample yet
    prev = fb.position_counts.copy()
    fb = p.sync(zero, OFF)
    np.testing.assert_array_equal(fb.velocity_counts_per_s, (fb.position_counts - prev) * 10000)


def test_encoder_offsets_and_directions_are_applied():
    wired = dataclasses.replace(DESC, joint_offset_counts=np.array([1000, 0, -5, 0]), joint_direction=np.array([-1, 1, 1, -1]))
    a = Plant(DESC).sync(np.zeros(4, dtype=np.int64), OFF).position_counts.copy()
    b = Plant(wired).sync(np.zeros(4, dtype=np.int64), OFF).position_counts.copy()
    q = Plant(DESC).joint_positions()
    cpr = DESC.counts_per_rev
    assert b[0] == 1000 - math.floor(q[0] * cpr / (2 * math.pi)) and b[1] == a[1] and b[2] == a[2] - 5
    # a torque on a reversed axis turns the joint the other way
    pa, pb = Plant(DESC), Plant(wired)
    for _ in range(200):
        pa.sync(unm([0, 0, 0, 1.0]), ON)
        pb.sync(unm([0, 0, 0, -1.0]), ON)
    np.testing.assert_allclose(pa.pose, pb.pose, atol=1e-15)


def test_leaving_the_workspace_stops_the_integration_and_says_so():
    p = Plant(DESC, friction=False, initial_pose_dot=[3.0, 0.0, 0.0])
    zero = np.zeros(4, dtype=np.int64)
    for _ in range(5000):
        p.sync(zero, OFF)
    assert p.failed and not p.ok
    frozen = p.pose
    p.sync(zero, OFF)
    np.testing.assert_array_equal(p.pose, frozen)


def test_friction_brings_the_robot_to_rest():
    p = Plant(DESC, initial_pose_dot=[0.05, 0.0, 0.0])
    zero = np.zeros(4, dtype=np.int64)
    for _ in range(20000):
        p.sync(zero, OFF)
    assert np.all(np.abs(p.pose_dot) < 1e-6)


def test_sample_then_apply_is_the_same_sync():
    """An emulator may answer a SYNC (sample) before it applies the new commands: the two
    halves give the same feedback and state as one sync, bit for bit."""
    a, b = Plant(DESC), Plant(DESC)
    rng = np.random.default_rng(1)
    for _ in range(3000):
        target = (rng.normal(size=4) * 2e6).astype(np.int64)
        fa = a.sync(target, ON)
        pa, va, ta = fa.position_counts.copy(), fa.velocity_counts_per_s.copy(), fa.torque_actual_nm.copy()
        fb = b.sample()
        np.testing.assert_array_equal(fb.position_counts, pa)
        np.testing.assert_array_equal(fb.velocity_counts_per_s, va)
        np.testing.assert_array_equal(fb.torque_actual_nm, ta)
        np.testing.assert_array_equal(b.apply(target, ON), fa.torque_limited)
    np.testing.assert_array_equal(a.state, b.state)
    assert a.cycle_period_s == PERIOD


def test_each_joint_has_its_own_encoder_resolution():
    from rt_controller.hardware.base import JointScaling

    mixed = dataclasses.replace(DESC, joint_counts_per_rev=np.array([1_280_000, 640_000, 1_280_000, 2_560_000]))
    p = Plant(mixed)
    fb = p.sync(np.zeros(4, dtype=np.int64), OFF)
    q_true = p.joint_positions()
    np.testing.assert_array_equal(fb.position_counts, np.floor(q_true * mixed.joint_counts_per_rev / (2 * np.pi)).astype(np.int64))
    q, q_dot = np.empty(4), np.empty(4)
    JointScaling.from_description(mixed).to_joint(fb.position_counts, fb.velocity_counts_per_s, q, q_dot)
    # the controller reads each joint back to within one count of that joint's encoder
    assert np.all(np.abs(q - q_true) <= 2 * np.pi / mixed.joint_counts_per_rev)


def test_preparing_the_coming_period_changes_nothing():
    """Lock-step: integrating a period right after the commands were applied (prepare) and
    only latching at the next SYNC is the same as integrating at the SYNC, bit for bit."""
    a, b = Plant(DESC), Plant(DESC)
    rng = np.random.default_rng(4)
    for _ in range(2000):
        target = (rng.normal(size=4) * 2e6).astype(np.int64)
        fa = a.sync(target, ON)
        fb = b.sample()
        np.testing.assert_array_equal(fb.position_counts, fa.position_counts)
        np.testing.assert_array_equal(fb.velocity_counts_per_s, fa.velocity_counts_per_s)
        b.apply(target, ON)
        b.prepare()
    fb = b.sample()
    fa = a.sync(np.zeros(4, dtype=np.int64), ON)
    np.testing.assert_array_equal(fb.position_counts, fa.position_counts)
    # pose, velocities, lagged torque, I^2 t, time: everything but the command just applied
    np.testing.assert_array_equal(a.state[:10], b.state[:10])
    np.testing.assert_array_equal(a.state[14:20], b.state[14:20])
