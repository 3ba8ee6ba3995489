"""The control laws: nonlinear gains, projection, configuration refusals, the cycle timeline,
and the closed loop (stability, adaptation) in both scenarios."""

import copy
import math
import tomllib

import numpy as np
import pytest

from dualv import kinematics as kin
from dualv import lumped_model as lm
from dualv.description import load_description
from user_errors import ConfigError
from dualv.trajectory import build_trajectory
from edcal.simulation import simulate
from plant_emulator.identification import effective_platform_parameters
from rt_controller import laws
from rt_controller.config import config_from_dict, default_config_path, load_controller_config
from rt_controller.controller import Controller
from rt_controller.telemetry.record import empty_records

DESC = load_description()
DEFAULT = tomllib.loads(default_config_path().read_text())


# ------------------------------------------------------------------ nonlinear gains (eq. 13-15)
def kp_of(e, cfg):
    floor = cfg.kp0 * cfg.delta_p ** (cfg.alpha_p - 1)
    return laws.nonlinear_gain(cfg.kp0, cfg.alpha_p, cfg.delta_p, floor, e)


def kv_of(r, cfg):
    floor = cfg.kv0 * cfg.delta_v ** (cfg.alpha_v - 1)
    return laws.nonlinear_gain(cfg.kv0, cfg.alpha_v, cfg.delta_v, floor, r)


def test_nonlinear_gains_are_continuous_at_delta_and_constant_below():
    cfg = load_controller_config("edcal")
    floor = cfg.kp0 * cfg.delta_p ** (cfg.alpha_p - 1)
    assert floor == pytest.approx(44000 * 2e-3**0.45)
    for sign in (1, -1):
        assert kp_of(sign * cfg.delta_p, cfg) == floor
        assert kp_of(sign * cfg.delta_p * (1 + 1e-9), cfg) == pytest.approx(floor, rel=1e-8)
        assert kp_of(sign * cfg.delta_p * 0.5, cfg) == floor
        assert kp_of(0.0, cfg) == floor
        assert kv_of(sign * cfg.delta_v * (1 + 1e-9), cfg) == pytest.approx(cfg.kv0 * cfg.delta_v**0.3, rel=1e-8)
    # above delta the gain grows as |e|^(alpha - 1)
    assert kp_of(4 * cfg.delta_p, cfg) / kp_of(2 * cfg.delta_p, cfg) == pytest.approx(2**0.45)
    assert kv_of(-10 * cfg.delta_v, cfg) / kv_of(5 * cfg.delta_v, cfg) == pytest.approx(2**0.3)


def test_nonlinear_gains_respect_the_bounds_of_eq_14_15():
    cfg = load_controller_config("edcal")
    rng = np.random.default_rng(0)
    for _ in range(200):
        e = rng.normal(size=4) * 10 ** rng.uniform(-4, -1)
        r = rng.normal(size=4) * 10 ** rng.uniform(-3, 0)
        kp = np.array([kp_of(x, cfg) for x in e])
        kv = np.array([kv_of(x, cfg) for x in r])
        kpm = cfg.kp0 * cfg.delta_p ** (cfg.alpha_p - 1)
        kpM = cfg.kp0 * (cfg.delta_p ** (cfg.alpha_p - 1) + np.max(np.abs(e)) ** (cfg.alpha_p - 1))
        kvm = cfg.kv0 * cfg.delta_v ** (cfg.alpha_v - 1)
        kvM = cfg.kv0 * (cfg.delta_v ** (cfg.alpha_v - 1) + np.max(np.abs(r)) ** (cfg.alpha_v - 1))
        assert np.all(kp >= kpm) and np.all(kp <= kpM)
        assert np.all(kv >= kvm) and np.all(kv <= kvM)


# ------------------------------------------------------------------ projection (eq. 37-38)
def projection_at(pose):
    geo = DESC.geometry()
    q = np.empty(4)
    kin.ik(geo, np.asarray(pose, float), q)
    jm = np.empty((4, 3))
    kin.inverse_jacobian(geo, np.asarray(pose, float), q, jm)
    jtp = np.empty((4, 3))
    lm.pseudo_inverse_transpose(jm, np.empty((3, 3)), jtp)
    r = np.empty((4, 4))
    lm.projection(jm, jtp, r)
    return jm, jtp, r


@pytest.mark.parametrize("pose", [[0, 0, 0], [0.04, 0.1, 0], [-0.03, 0.05, 0.17], [0.0, -0.1, -0.17]])
def test_projection_is_an_orthogonal_projector_onto_the_range_of_jm(pose):
    jm, jtp, r = projection_at(pose)
    np.testing.assert_allclose(r @ r, r, atol=1e-13)
    np.testing.assert_allclose(r, r.T, atol=1e-13)
    assert np.linalg.matrix_rank(r, tol=1e-9) == 3
    np.testing.assert_allclose(jm.T @ jtp, np.eye(3), atol=1e-13)  # Jm^{T+} is a right inverse of Jm^T


@pytest.mark.parametrize("pose", [[0, 0, 0], [0.04, 0.1, 0], [-0.03, 0.05, 0.17]])
def test_projection_removes_exactly_the_internal_forces(pose):
    jm, _, r = projection_at(pose)
    rng = np.random.default_rng(1)
    # the internal-force direction: the null space of Jm^T
    null = np.linalg.svd(jm.T)[2][-1]
    np.testing.assert_allclose(jm.T @ null, 0.0, atol=1e-13)
    for _ in range(20):
        useful = jm @ rng.normal(size=3)  # in the range of Jm
        internal = rng.normal() * null
        projected = r @ (useful + internal)
        np.testing.assert_allclose(projected, useful, atol=1e-12)
        # the platform feels the same force with and without the internal part
        np.testing.assert_allclose(jm.T @ projected, jm.T @ (useful + internal), atol=1e-12)


# ------------------------------------------------------------------ configuration refusals
def edited(**changes):
    data = copy.deepcopy(DEFAULT)
    for dotted, value in changes.items():
        section, key = dotted.split("__")
        data[section][key] = value
    return data


@pytest.mark.parametrize(
    "kind, changes, message",
    [
        ("edcal", {"edcal__alpha_p": 1.0}, r"edcal\.alpha_p = 1\.0: must be greater than 1 \(Theorem 1"),
        ("edcal", {"edcal__alpha_v": 0.8}, r"edcal\.alpha_v = 0\.8: must be greater than 1 \(Theorem 1"),
        ("edcal", {"edcal__delta_p": 0.0}, r"edcal\.delta_p = 0\.0: must be positive"),
        ("edcal", {"edcal__delta_v": -0.1}, r"edcal\.delta_v = -0\.1: must be positive"),
        ("edcal", {"edcal__kp0": -5.0}, r"edcal\.kp0 = -5\.0: must be positive .*positive definite"),
        ("dcal", {"dcal__kv": 0.0}, r"dcal\.kv = 0\.0: must be positive"),
        ("pd", {"pd__kp": "high"}, r"pd\.kp = 'high': must be a finite number"),
        ("dcal", {"common__lambda": 0.0}, r"common\.lambda = 0\.0: must be positive"),
        ("dcal", {"common__sigma": -1.0}, r"common\.sigma = -1\.0: must be positive"),
        ("dcal", {"adaptation__gain": [[1.0, 0.0], [0.0, -0.02]]}, r"must be positive definite"),
        ("dcal", {"adaptation__gain": [[1.0, 0.5], [0.0, 1.0]]}, r"must be symmetric"),
        ("dcal", {"adaptation__gain": [[1.0, 2.0], [2.0, 1.0]]}, r"must be positive definite \(eigenvalues \[-1\.0, 3\.0\]\)"),
        ("dcal", {"adaptation__gian": 1}, r"adaptation\.gian: unknown field; did you mean 'gain'\?"),
        ("dcal", {"limits__following_error": 0.0}, r"limits\.following_error = 0\.0: must be positive"),
    ],
)
def test_configurations_that_break_the_stability_conditions_are_refused(kind, changes, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(kind, edited(**changes), "test.toml")


def test_an_unknown_controller_and_a_missing_file_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="unknown controller 'lqr'"):
        config_from_dict("lqr", DEFAULT)
    with pytest.raises(ConfigError, match="no such file"):
        load_controller_config("dcal", tmp_path / "missing.toml")


def test_the_paper_preset_has_the_papers_adaptation_gain():
    from pathlib import Path

    cfg = load_controller_config("dcal", Path(default_config_path()).with_name("controller_paper.toml"))
    np.testing.assert_array_equal(cfg.adaptation_gain, np.diag([1.0, 0.02]))
    assert (cfg.kp, cfg.kv) == (3500.0, 25.0)


# ------------------------------------------------------------------ one step
def one_controller(kind="dcal"):
    cfg = load_controller_config(kind)
    traj = build_trajectory(DESC, cfg.rate_hz, 0.5)
    return Controller(cfg, DESC, traj, records=empty_records(10)), traj


def test_a_non_finite_feedback_gives_a_zero_command():
    ctrl, traj = one_controller()
    q = traj.q[0].copy()
    q[2] = np.nan
    assert ctrl.update(0, q, np.zeros(4)) == laws.STEP_BAD_FEEDBACK
    np.testing.assert_array_equal(ctrl.torque, 0.0)
    assert ctrl.bad_steps == 1


def test_a_saturated_command_keeps_its_direction():
    ctrl, traj = one_controller("pd")
    q = traj.q[0] + np.array([0.04, -0.03, 0.02, 0.01])  # a large error, inside the following-error limit
    ctrl.update(0, q, np.zeros(4))
    rec = ctrl.records[0]
    assert np.max(np.abs(ctrl.torque)) == pytest.approx(127.0)
    _, _, r = projection_at(traj.pose[0])
    full = r @ rec["torque_input"]
    np.testing.assert_allclose(ctrl.torque / np.linalg.norm(ctrl.torque), full / np.linalg.norm(full), atol=1e-12)


def test_pd_does_not_adapt_and_dcal_does():
    for kind, adapts in (("pd", False), ("dcal", True)):
        ctrl, traj = one_controller(kind)
        ctrl.update(2600, traj.q[2600] - 1e-3, traj.q_dot[2600], 0)  # mid-segment: nonzero acceleration
        assert (np.any(ctrl.theta_hat != 0.0)) == adapts


def test_a_torque_computed_at_sync_k_acts_from_sync_k_plus_1():
    """The timeline of one cycle (docs/bus-protocol.md section 3), in process: a command sent
    after the samples of SYNC 0 must not show in the samples of SYNC 1 (it is applied at SYNC 1)
    but must at SYNC 2. ``read`` is the SYNC."""
    from plant_emulator.plant import Plant
    from rt_controller.hardware.base import JointScaling
    from rt_controller.hardware.inprocess import InProcessHardware

    def run(torque):
        plant = Plant(DESC, friction=False)
        hw = InProcessHardware(plant, JointScaling.from_description(DESC))
        seen = []
        for k in range(3):
            q, _ = hw.read()
            seen.append(q.copy())
            hw.write(np.array(torque if k == 0 else [0.0] * 4))
        return seen, plant

    still, _ = run([0.0] * 4)
    pushed, _ = run([100.0, -100.0, 100.0, -100.0])
    np.testing.assert_array_equal(pushed[0], still[0])
    np.testing.assert_array_equal(pushed[1], still[1])
    assert np.any(pushed[2] != still[2])
    # and the feedback is quantized to whole encoder counts
    counts = pushed[2] * DESC.counts_per_rev / (2 * math.pi)
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)


# ------------------------------------------------------------------ closed loop, 20 s
@pytest.fixture(scope="module")
def runs():
    out = {}
    for kind in ("pd", "dcal", "edcal"):
        for scenario in ("nominal", "payload"):
            out[kind, scenario] = simulate(kind, scenario, 20.0, keep_records=False)[0]
    return out


@pytest.fixture(scope="module")
def effective():
    traj = build_trajectory(DESC, 10000.0, 2.0)
    return {s: effective_platform_parameters(DESC, traj, s)["theta_effective"] for s in ("nominal", "payload")}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["pd", "dcal", "edcal"])
@pytest.mark.parametrize("scenario", ["nominal", "payload"])
def test_every_controller_is_stable_in_both_scenarios(runs, kind, scenario):
    r = runs[kind, scenario]
    assert r["stable"], r["stop_reason"]
    assert r["cycles"] == 200000
    assert r["rmse_xy_m"] < 1e-3 and r["rmse_alpha_deg"] < 0.1
    assert r["max_abs_torque_nm"] < 30.0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["dcal", "edcal"])
def test_the_adaptation_converges_to_the_platform_parameters(runs, effective, kind):
    """Within 10 % of the best lumped fit to the emulated robot after 20 s. The lumped values
    themselves (2.111 kg, 0.016865 kg m^2) are 11 % and 17 % above that fit, because the full
    model's couplers carry less inertia than the lumped model assumes
    (see test_plant.test_the_lumped_model_differs_from_the_full_one_by_the_couplers_rotation)."""
    r = runs[kind, "nominal"]
    assert r["theta_hat"] == pytest.approx(effective["nominal"], rel=0.10)
    assert r["theta_lumped"] == pytest.approx([2.111, 0.016865], rel=1e-4)
    m_err, i_err = (np.array(r["theta_hat"]) / np.array(r["theta_lumped"]) - 1.0)
    assert -0.15 < m_err < 0.0 and -0.25 < i_err < 0.0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["dcal", "edcal"])
def test_the_payload_moves_the_estimates_to_the_new_values(runs, effective, kind):
    nominal = np.array(runs[kind, "nominal"]["theta_hat"])
    payload = np.array(runs[kind, "payload"]["theta_hat"])
    assert payload == pytest.approx(effective["payload"], rel=0.10)
    # the shift is the payload's mass and inertia (4.0 kg, 0.025 kg m^2), within 10 %
    assert payload - nominal == pytest.approx([4.0, 0.025], rel=0.10)
    assert runs[kind, "payload"]["theta_lumped"] == pytest.approx([6.111, 0.041865], rel=1e-4)


@pytest.mark.slow
def test_the_model_helps(runs):
    """DCAL and EDCAL track better than the PD with the same feedback gains."""
    for scenario in ("nominal", "payload"):
        pd = runs["pd", scenario]["rmse_xy_m"]
        assert runs["dcal", scenario]["rmse_xy_m"] < 0.5 * pd
        assert runs["edcal", scenario]["rmse_xy_m"] < 0.5 * pd
