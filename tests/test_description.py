"""The robot description: the defaults docs/robot.md gives, and refusals that name the field
and the problem."""

import copy
import subprocess
import sys
import tomllib

import pytest

from dualv.description import default_description_path, description_from_dict, load_description
from user_errors import ConfigError

DEFAULT = tomllib.loads(default_description_path().read_text())


def edited(**changes):
    data = copy.deepcopy(DEFAULT)
    for dotted, value in changes.items():
        node = data
        parts = dotted.split("__")
        for p in parts[:-1]:
            node = node[p]
        if value is None:
            del node[parts[-1]]
        else:
            node[parts[-1]] = value
    return data


def test_default_description_holds_the_documented_values():
    d = load_description()
    assert d.counts_per_rev == 1_280_000
    assert d.lumped_m_ta() == pytest.approx(0.098324, abs=1e-6)
    assert d.lumped_theta("nominal") == pytest.approx([2.111, 0.016865], abs=5e-7)
    assert d.lumped_theta("payload") == pytest.approx([6.111, 0.041865], abs=5e-7)
    assert d.counter_radius == pytest.approx((1.169 * 0.14 + 0.606 * 0.14) / 7.983, abs=1e-5)
    assert d.max_speed_rpm == 550 and d.peak_torque == 127 and d.continuous_torque == 22


def test_every_value_says_where_it_comes_from():
    d = load_description()
    assert d.source_of("bodies.crank.mass") == "paper"
    assert d.source_of("geometry.base_joints") == "assumed"
    assert d.source_of("bodies.platform.inertia") == "assumed"  # Table 1's 0.22 read as 0.0022
    assert set(d.sources.values()) <= {"paper", "assumed", "derived"}
    assert len(d.sources) > 40


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"bodies__crank__mass": -1.0}, r"bodies\.crank\.mass = -1\.0: must be positive \(kg\)"),
        ({"bodies__coupler__inertia": {"value": -0.1, "source": "user"}}, r"bodies\.coupler\.inertia = -0\.1: must not be negative"),
        ({"geometry__crank_lenght": 0.3}, r"geometry\.crank_lenght: unknown field; did you mean 'crank_length'\?"),
        ({"friction": None}, r"\[friction\]: missing section"),
        ({"geometry__elbow_signs": [1, 1, 0, -1]}, r"geometry\.elbow_signs .* each -1 or \+1"),
        ({"drive__continuous_torque": 200.0}, r"continuous_torque = 200\.0: larger than drive\.peak_torque"),
        ({"encoder__lines": 5000.5}, r"encoder\.lines .* positive integer"),
        ({"mounting__orientation": "sideways"}, r"must be 'horizontal' or 'vertical'"),
        ({"bodies__crank__mass": {"value": 1.0, "source": "guess"}}, r"source = 'guess': must be one of"),
    ],
)
def test_bad_descriptions_are_refused_naming_the_field(changes, message):
    with pytest.raises(ConfigError, match=message):
        description_from_dict(edited(**changes), "bad.toml")


def test_every_problem_is_reported_at_once():
    with pytest.raises(ConfigError) as exc:
        description_from_dict(edited(bodies__crank__mass=-1.0, bodies__platform__mass=0.0), "bad.toml")
    assert "2 problems" in str(exc.value)


def test_an_unreachable_home_pose_is_refused():
    far = [[-0.9, 0.366], [-0.9, -0.366], [0.9, 0.366], [0.9, -0.366]]
    with pytest.raises(ConfigError, match=r"geometry\.home_pose .* unreachable: leg 1"):
        description_from_dict(edited(geometry__base_joints=far), "far.toml")


def test_a_singular_home_pose_is_refused():
    # base joints placed so that each leg is stretched almost straight at home
    near = [[-0.11 - 0.555, 0.0], [-0.11 - 0.555, -0.01], [0.11 + 0.555, 0.0], [0.11 + 0.555, -0.01]]
    with pytest.raises(ConfigError, match=r"geometry\.home_pose .* singularity"):
        description_from_dict(edited(geometry__base_joints=near), "straight.toml")


def test_missing_and_malformed_files_give_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_description(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_description(bad)


def test_every_command_takes_another_description(tmp_path):
    text = default_description_path().read_text().replace('name = "dualv-default"', 'name = "my-robot"')
    text = text.replace("platform_length = { value = 0.22,", "platform_length = { value = 0.20,")
    path = tmp_path / "mine.toml"
    path.write_text(text)
    out = subprocess.run(
        [sys.executable, "-m", "edcal", "model", "--pose", "0,0,0", "--robot", str(path), "--json"], capture_output=True, text=True, check=True
    )
    import json

    data = json.loads(out.stdout)
    assert data["robot"] == "my-robot"
    # a shorter platform changes the home joint angles
    assert abs(data["q_deg"][0] - (-112.78)) > 0.1
