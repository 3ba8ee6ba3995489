"""Bad input on the command line: one line that says what is wrong and what to do, exit status
2, no traceback, and nothing run that would lose its results at the end."""

from __future__ import annotations

import json

import pytest

from edcal.cli import join_negative_values, main


def run_cli(argv: list[str]) -> int:
    """The command line's exit status, whether it returned or argparse exited."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code)


def last_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert err and "Traceback" not in "\n".join(err)
    return err[-1]


def test_a_negative_pose_is_a_value_not_an_option(capsys):
    assert run_cli(["model", "--pose", "-40,-100,0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pose_mm_deg"] == pytest.approx([-40.0, -100.0, 0.0])
    assert join_negative_values(["run", "--rate", "-5", "--lockstep", "--duration", "2"]) == ["run", "--rate=-5", "--lockstep", "--duration", "2"]
    assert join_negative_values(["model", "--pose=-1,2,3"]) == ["model", "--pose=-1,2,3"]


def test_a_json_path_that_is_a_directory_is_refused_before_the_run(tmp_path, capsys):
    assert run_cli(["simulate", "--duration", "0.05", "--json", str(tmp_path)]) == 2
    line = last_error_line(capsys)
    assert "is a directory" in line and "give a file name" in line
    assert list(tmp_path.iterdir()) == []  # and nothing was left beside it
    assert not (tmp_path.parent / (tmp_path.name + ".tmp")).exists()


def test_a_json_path_that_cannot_be_written_is_refused_before_the_run(tmp_path, capsys):
    target = tmp_path / "not-a-folder"
    target.write_text("a file")
    assert run_cli(["simulate", "--duration", "0.05", "--json", str(target / "out.json")]) == 2
    assert "cannot write" in last_error_line(capsys)


def test_a_json_path_in_a_new_folder_is_written(tmp_path):
    out = tmp_path / "new" / "sub" / "result.json"
    assert run_cli(["simulate", "--duration", "0.05", "--quiet", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["cycles"] == 500
    assert not out.with_name("result.json.tmp").exists()


def test_no_missing_feedback_allowed_is_refused(capsys):
    assert run_cli(["run", "--interface", "uvcan", "--channel", "x", "--max-missing-feedback", "0"]) == 2
    assert "must be at least 1" in last_error_line(capsys)


def test_an_interface_without_a_channel_is_one_line(capfd, monkeypatch):
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setenv("HOME", "/nonexistent")  # no ~/.canrc
    assert run_cli(["run", "--interface", "uvcan", "--duration", "0.1", "--no-telemetry", "--quiet"]) == 2
    line = last_error_line(capfd)
    assert "no CAN channel" in line and "--channel" in line
