"""``edcal sweep``: every combination of the swept values is one in-process run; a key the
configuration does not have is refused on one line."""

from __future__ import annotations

import json

from edcal.cli import main


def test_a_sweep_runs_every_combination(tmp_path, capsys):
    out = tmp_path / "sweep.json"
    assert main(["sweep", "--duration", "0.05", "--set", "common.lambda=40,140", "--set", "common.sigma=1e4,1e5", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["overrides"] for r in rows] == [
        {"common.lambda": 40.0, "common.sigma": 1e4}, {"common.lambda": 40.0, "common.sigma": 1e5},
        {"common.lambda": 140.0, "common.sigma": 1e4}, {"common.lambda": 140.0, "common.sigma": 1e5}]  # fmt: skip
    assert all(r["stable"] and r["rmse_xy_m"] > 0 for r in rows)
    assert "RMSE_xy" in capsys.readouterr().out


def test_an_unknown_key_is_one_line_and_exit_status_2(capsys):
    assert main(["sweep", "--duration", "0.05", "--set", "common.lamda=40"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "common.lamda" in err[0] and "unknown field" in err[0]


def test_a_sweep_runs_on_the_plant_profile_it_is_given(tmp_path):
    out = tmp_path / "lab.json"
    assert main(["sweep", "--duration", "0.05", "--plant-profile", "dualv-lab", "--set", "common.lambda=140", "--json", str(out)]) == 0
    ideal = tmp_path / "ideal.json"
    assert main(["sweep", "--duration", "0.05", "--set", "common.lambda=140", "--json", str(ideal)]) == 0
    (lab,), (plain,) = json.loads(out.read_text()), json.loads(ideal.read_text())
    assert lab["plant_profile"]["name"] == "dualv-lab" and plain["plant_profile"]["name"] == "ideal"
    assert lab["rmse_xy_m"] != plain["rmse_xy_m"]
