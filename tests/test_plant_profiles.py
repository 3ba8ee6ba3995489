"""Plant profiles (docs/plant-profiles.md): ``ideal`` is the plant without a profile to the last
digit, each error source does what its model says in isolation, a bad profile is refused with
the field named."""

from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest

from dualv.description import load_description
from edcal.cli import main
from plant_emulator import dynamics as dyn
from plant_emulator import profile as prof
from plant_emulator.plant import Plant
from plant_emulator.profile import load_profile, profile_from_dict, profile_toml
from user_errors import ConfigError

DESC = load_description()
PERIOD = 1e-4
ON = np.ones(4, dtype=np.bool_)
OFF = np.zeros(4, dtype=np.bool_)

#: `edcal simulate --controller dcal --duration 2` before plant profiles existed.
BEFORE_PROFILES_DCAL_2S = {"rmse_xy_m": 8.911497593937661e-05, "rmse_alpha_deg": 0.004469582651906046}


def entry(value, unit, source="assumed", **kw):
    return {"value": value, "unit": unit, "source": source, **kw}


def profile(**sections) -> prof.PlantProfile:
    return profile_from_dict({"name": "test", **sections})


def unm(nm) -> np.ndarray:
    return np.round(np.asarray(nm, dtype=float) * 1e6).astype(np.int64)


# ------------------------------------------------------------------------------- ideal
def test_simulate_is_bit_identical_with_and_without_the_ideal_profile(tmp_path):
    plain, named = tmp_path / "plain.json", tmp_path / "ideal.json"
    base = ["simulate", "--controller", "dcal", "--duration", "2", "--quiet"]
    assert main([*base, "--json", str(plain)]) == 0
    assert main([*base, "--plant-profile", "ideal", "--json", str(named)]) == 0
    a, b = json.loads(plain.read_text()), json.loads(named.read_text())
    for key in ("wall_s", "host"):
        a.pop(key), b.pop(key)
    assert a == b
    assert a["plant_profile"]["name"] == "ideal" and len(a["plant_profile"]["hash"]) == 12
    for key, value in BEFORE_PROFILES_DCAL_2S.items():
        assert a[key] == value  # the plant before profiles, to the last digit


def test_ideal_profile_is_empty_and_every_flag_is_off():
    ideal = load_profile("ideal")
    assert ideal.values == {} and prof.is_ideal(ideal)
    pr = Plant(DESC).pr
    assert pr[prof.PR_DYNAMICS_ON] == pr[prof.PR_DRIVE_ON] == pr[prof.PR_ENCODER_ON] == 0.0


def test_dualv_lab_profile_loads_with_a_source_for_every_value():
    lab = load_profile("dualv-lab")
    assert lab.values and all(v.source in prof.SOURCES for v in lab.values.values())
    assert set(lab.free) <= set(lab.values)
    # the written TOML reads back to the same plant
    again = profile_from_dict(tomllib.loads(profile_toml(lab)))
    assert again.hash == lab.hash


# ----------------------------------------------------------------------- error sources
def test_cogging_at_rest_follows_its_period():
    n, a, phase = 132, 0.2, 0.7
    p = Plant(DESC, profile=profile(cogging={"periods_per_rev": entry(n, "1/rev"), "amplitude": entry(a, "N m"),
                                              "phase": entry(phase, "rad")}))
    for q in (0.1, -1.96, 2.3):
        tau = dyn.profile_joint_torque(p.pr, 0, q, 0.0, 0.0)
        assert tau == pytest.approx(a * math.sin(n * q + phase), abs=1e-12)
        assert dyn.profile_joint_torque(p.pr, 0, q + 2 * math.pi / n, 0.0, 0.0) == pytest.approx(tau, abs=1e-9)
    # in the plant at rest, the generalized force is that of the cogging torques on the joints
    m, f_prof, f_ref, q, qd = np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(4), np.empty(4)
    ideal = Plant(DESC)
    dyn.mass_matrix_and_forces(p.geo, p.pp, DESC.home_pose, np.zeros(3), np.zeros(4), m, f_prof, q, qd, p.pr)
    cog = a * np.sin(n * q + phase)
    dyn.mass_matrix_and_forces(ideal.geo, ideal.pp, DESC.home_pose, np.zeros(3), cog, m, f_ref, q, qd)
    np.testing.assert_allclose(f_prof, f_ref, rtol=1e-12, atol=1e-14)


def test_current_loop_lag_delays_a_torque_step_by_its_time_constant():
    tc = 1e-3
    p = Plant(DESC, profile=profile(drive={"current_loop_time_constant": entry(tc, "s")}))
    p.sync(unm([10.0, 0, 0, 0]), ON)
    for _ in range(10):  # one time constant later
        p.sync(unm([10.0, 0, 0, 0]), ON)
    assert p.feedback.torque_actual_nm[0] == pytest.approx(10.0 * (1 - math.exp(-1.0)), rel=1e-9)


def test_extra_delay_holds_the_command_for_its_periods():
    p = Plant(DESC, profile=profile(drive={"extra_delay_periods": entry(2, "periods")}))
    seen = []
    for _ in range(4):
        p.sync(unm([10.0, 0, 0, 0]), ON)
        seen.append(p.state[10])  # the current loop's reference
    assert seen == [0.0, 0.0, 10.0, 10.0]


def test_torque_gain_and_deadband_shape_the_applied_torque():
    p = Plant(DESC, profile=profile(drive={"torque_gain": entry([1.1, 1, 1, 1], ""), "deadband": entry(0.5, "N m")}))
    p.sync(unm([10.0, 0.3, -2.0, 0]), ON)
    np.testing.assert_allclose(p.state[10:14], [9.5 * 1.1, 0.0, -1.5, 0.0])


def test_friction_dissipates_energy_at_its_rate():
    fr = profile(friction={"coulomb_positive": entry(0.6, "N m"), "coulomb_negative": entry(0.4, "N m"),
                           "viscous": entry(0.1, "N m s/rad"), "stribeck_torque": entry(0.3, "N m"),
                           "stribeck_velocity": entry(0.05, "rad/s"), "smoothing_velocity": entry(0.001, "rad/s")})
    p = Plant(DESC, profile=fr, gravity=False, initial_pose_dot=[0.02, -0.03, 0.1])
    p.sync(unm([0, 0, 0, 0]), OFF)

    def power() -> float:
        """Friction power at the plant's state: sum of F(q_dot_i) q_dot_i [W]."""
        m, f, q, qd = np.empty((3, 3)), np.empty(3), np.empty(4), np.empty(4)
        dyn.mass_matrix_and_forces(p.geo, p.pp, p.state[0:3], p.state[3:6], np.zeros(4), m, f, q, qd, p.pr)
        return sum(((0.6 if v >= 0 else 0.4) + 0.3 * math.exp(-(v / 0.05) ** 2)) * math.tanh(v / 0.001) * v + 0.1 * v * v
                   for v in qd)

    e0, p0 = p.energy(), power()
    p.sync(unm([0, 0, 0, 0]), OFF)
    assert (e0 - p.energy()) / PERIOD == pytest.approx(0.5 * (p0 + power()), rel=1e-4)  # trapezoid over one period


def test_encoder_noise_is_seeded_and_a_same_resolution_encoder_reads_as_the_ideal_one():
    noisy = profile(encoder={"noise": entry(2.0, "counts"), "seed": entry(7, "")})
    a, b = Plant(DESC, profile=noisy), Plant(DESC, profile=noisy)
    ra = [a.sync(unm([0] * 4), OFF).position_counts.copy() for _ in range(20)]
    rb = [b.sync(unm([0] * 4), OFF).position_counts.copy() for _ in range(20)]
    np.testing.assert_array_equal(ra, rb)
    ideal = Plant(DESC).sync(unm([0] * 4), OFF).position_counts
    assert np.std(np.asarray(ra) - ideal) == pytest.approx(2.0, rel=0.35)
    same = Plant(DESC, profile=profile(encoder={"interpolation": entry(DESC.encoder_interpolation, "")}))
    np.testing.assert_array_equal(same.sync(unm([0] * 4), OFF).position_counts, ideal)
    coarse = Plant(DESC, profile=profile(encoder={"interpolation": entry(1, "")}))
    step = DESC.encoder_interpolation
    assert np.all(np.abs(coarse.sync(unm([0] * 4), OFF).position_counts - ideal) <= step // 2 + 1)


def test_arm_inertia_error_changes_only_the_plant():
    p = Plant(DESC, profile=profile(model_error={"arm_inertia": entry([0.2, 0, 0, 0], "")}))
    assert p.pr[prof.PR_J_CRANK_GROUP] == pytest.approx(1.2 * DESC.crank_group_inertia())
    assert p.pr[prof.PR_J_CRANK_GROUP + 1] == DESC.crank_group_inertia()


# ------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "sections, named",
    [
        ({"friction": {"coulomb": entry(0.5, "N m")}}, "friction.coulomb: unknown field; did you mean 'coulomb_positive'?"),
        ({"friction": {"viscous": entry(0.5, "N m s/deg")}}, "friction.viscous: unit = 'N m s/deg'"),
        ({"drive": {"torque_gain": entry(-1.0, "")}}, "drive.torque_gain = -1.0: must be positive"),
        ({"cogging": {"amplitude": entry(0.2, "N m", source="guess")}}, "cogging.amplitude: source = 'guess'"),
        ({"cogging": {"amplitude": entry(0.9, "N m", range=[0.0, 0.5])}}, "outside its range"),
        ({"frictoin": {}}, "frictoin: unknown section; did you mean 'friction'?"),
    ],
)
def test_bad_profile_is_refused_with_the_field_named(sections, named):
    with pytest.raises(ConfigError, match=None) as exc:
        profile(**sections)
    assert named in str(exc.value)


def test_free_value_needs_a_range():
    with pytest.raises(ConfigError, match="cogging.amplitude has no range"):
        profile(cogging={"amplitude": entry(0.2, "N m")}, calibration={"free": ["cogging.amplitude"]})


@pytest.mark.parametrize("command", [["simulate", "--duration", "0.1"], ["compare", "--duration", "0.1"],
                                     ["emulate", "--interface", "virtual", "--channel", "x", "--lockstep"]])
def test_cli_refuses_a_bad_profile_in_one_line_with_status_2(tmp_path, capsys, command):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[drive]\ncurrent_loop_time_constant = { value = 0.1, unit = "ms", source = "assumed" }\n')
    assert main([*command, "--plant-profile", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "drive.current_loop_time_constant: unit = 'ms'" in err


# ------------------------------------------------------------------------ calibration
def test_calibrate_writes_a_calibrated_profile_with_its_residuals(tmp_path):
    out = tmp_path / "lab.toml"
    assert main(["calibrate", "--duration", "4.2", "--max-evaluations", "1", "--out", str(out), "--quiet"]) == 0
    cal = load_profile(str(out))
    lab = load_profile("dualv-lab")
    assert cal.free == lab.free
    assert all(cal.values[k].source == "calibrated" for k in cal.free)
    assert all(cal.values[k].source == lab.values[k].source for k in cal.values if k not in cal.free)
    assert cal.residuals["evaluations"] == 1 and "rmse_xy_m_nominal" in cal.residuals
    assert cal.residuals["rmse_xy_m_nominal"]["wanted"] == 4.8173e-4


def test_targets_for_edcal_are_refused(tmp_path, capsys):
    bad = tmp_path / "targets.toml"
    bad.write_text('name = "x"\ncontroller = "edcal"\n[[target]]\nmetric = "rmse_xy_m"\nscenario = "nominal"\nvalue = 1e-4\n')
    assert main(["calibrate", "--targets", str(bad), "--out", str(tmp_path / "o.toml")]) == 2
    assert "calibrated with DCAL only" in capsys.readouterr().err


def test_emulator_report_names_the_plant_profile():
    from plant_emulator.report import EmulatorReport, EndReport

    data = EmulatorReport()
    lab = load_profile("dualv-lab")
    EndReport(data, plant=Plant(DESC, profile=lab), bus=None, nodes=[], faults=None, clock=None, lockstep=True)
    assert data.plant_profile == lab.summary() and "dualv-lab" in data.format_text()
