"""Values that would switch a protection off are refused before anything runs, with the field
and the allowed range named: the following-error limit, the torque limit against the drives'
peak, gains that turn one encoder count into the peak torque, the rate, implausible bodies,
offsets the drives cannot report, and runs whose rows do not fit in memory."""

from __future__ import annotations

import copy
import tomllib

import pytest

from dualv.description import default_description_path, description_from_dict
from edcal.cli import main
from edcal.runs import prepare_run
from user_errors import ConfigError, UserError


@pytest.mark.parametrize(
    "kind, overrides, message",
    [
        ("dcal", {"limits.following_error": 1e9}, r"limits\.following_error = 1000000000\.0: at most 0\.5 rad"),
        ("dcal", {"limits.torque": 1e6}, r"limits\.torque = 1000000\.0: more than the drives' peak torque 127 N m"),
        ("edcal", {"edcal.kp0": 1e300}, r"edcal\.kp0 \(its floor gain .*more than 2\.587e\+07"),
        ("dcal", {"dcal.kv": 1e5}, r"dcal\.kv = 1e\+05 N m s/rad: more than 2587"),
        ("pd", {"loop.rate_hz": 1e9}, r"loop\.rate_hz = 1000000000\.0: at most 20000 Hz"),
    ],
)
def test_a_configuration_that_switches_a_protection_off_is_refused(kind, overrides, message):
    with pytest.raises(UserError, match=message):
        prepare_run(kind, "nominal", 0.05, keep_records=False, overrides=overrides)


def test_the_shipped_limits_are_accepted():
    for kind in ("pd", "dcal", "edcal"):
        prepare_run(kind, "nominal", 0.05, keep_records=False, overrides={"limits.following_error": 0.5, "limits.torque": 127.0})


def _description_with(path: tuple, value):
    data = tomllib.loads(default_description_path().read_text())
    changed = copy.deepcopy(data)
    table = changed
    for key in path[:-1]:
        table = table[key]
    entry = table[path[-1]]
    if isinstance(entry, dict):
        entry["value"] = value
    else:
        table[path[-1]] = value
    return changed


@pytest.mark.parametrize(
    "path, value, message",
    [
        (("bodies", "platform", "mass"), 1e308, r"bodies\.platform\.mass = 1e\+308: more than 1000 kg"),
        (("scenarios", "payload", "inertia"), 1e6, r"scenarios\.payload\.inertia = 1000000\.0: more than 100 kg m\^2"),
        (("joints", "offset_counts"), [10**20, 0, 0, 0], r"joints\.offset_counts = .*32-bit position"),
    ],
)
def test_an_implausible_description_is_refused_with_the_field_named(path, value, message):
    with pytest.raises(ConfigError, match=message):
        description_from_dict(_description_with(path, value))


def test_a_run_whose_rows_do_not_fit_in_memory_is_refused_before_allocating(capsys):
    assert main(["simulate", "--duration", "1000000", "--rrd", "never.rrd", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "GB of telemetry rows in memory" in err[0] and "--duration" in err[0]
