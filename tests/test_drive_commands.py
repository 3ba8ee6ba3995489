"""``edcal emulate`` and ``edcal scan``: argument checks and user errors (exit status 2)."""

from __future__ import annotations

import json

import pytest

from edcal.cli import main


def test_emulate_without_lockstep_runs_in_real_time(capsys, tmp_path):
    out = tmp_path / "r.json"
    assert main(["emulate", "--interface", "virtual", "--channel", "rt0", "--plant", "bench",
                 "--duration", "0.2", "--busy-poll-us", "0", "--quiet", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["mode"] == "real time" and report["stop_reason"] == "duration reached"
    assert set(report["timing"]) == {"sync_interval", "feedback", "processing", "bookkeeping", "plant", "own"}


@pytest.mark.parametrize("busy_poll_us,mapped", [("0", False), ("-1", True)], ids=["waits-in-the-kernel", "spins"])
def test_an_emulator_that_waits_in_the_kernel_takes_its_frames_on_the_socket(uvcan_channel, uvcan_dir, tmp_path,
                                                                             monkeypatch, busy_poll_us, mapped):
    """uvcan's shared memory queues pay for a receiver that polls; one that sleeps for each frame
    is woken sooner by the frame on its socket, so the emulator asks for that when it sleeps."""
    from drivers.uvcan import ring
    from drivers.uvcan.bus import UVCanBus

    names = []
    real_init = UVCanBus.__init__

    def spy(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        names.append(self.endpoint_path.name)

    monkeypatch.setattr(UVCanBus, "__init__", spy)
    assert main(["emulate", "--interface", "uvcan", "--channel", uvcan_channel, "--plant", "bench", "--duration", "0.05",
                 "--busy-poll-us", busy_poll_us, "--quiet", "--json", str(tmp_path / "r.json")]) == 0
    assert len(names) == 1
    assert names[0].endswith("m.ep") == (mapped and ring.SUPPORTED)


@pytest.mark.parametrize("argv,needle", [
    (["emulate", "--interface", "virtual", "--channel", "x", "--lockstep", "--plant", "bench",
      "--cycle-period-us", "0"], "--cycle-period-us"),
    (["emulate", "--interface", "virtual", "--channel", "x", "--lockstep", "--nodes", "1,200"], "1..127"),
    (["emulate", "--interface", "virtual", "--channel", "x", "--lockstep", "--robot", "/nonexistent.toml"],
     "no such file"),
    (["emulate", "--interface", "no-such-interface", "--channel", "x", "--lockstep", "--plant", "bench"],
     "cannot open CAN interface"),
    (["emulate", "--interface", "virtual", "--channel", "x", "--plant", "bench", "--inject", "explode:at=1"],
     "unknown kind 'explode'"),
    (["emulate", "--interface", "virtual", "--channel", "x", "--plant", "bench", "--inject", "fault:node=9,at=1"],
     "node must be one of the emulated node ids"),
    (["emulate", "--interface", "virtual", "--channel", "x", "--plant", "bench", "--cpu", "999"], "--cpu 999"),
    (["emulate", "--interface", "virtual", "--channel", "x", "--nodes", "1,2"], "4 joints"),
    (["scan", "--interface", "virtual", "--channel", "x", "--nodes", "a,b"], "--nodes"),
    (["scan", "--interface", "no-such-interface", "--channel", "x"], "cannot open CAN interface"),
])
def test_user_errors_are_reported_cleanly(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_emulate_runs_for_a_duration_and_reports(capsys, tmp_path):
    out = tmp_path / "r.json"
    assert main(["emulate", "--interface", "virtual", "--channel", "dur1", "--lockstep", "--plant", "bench",
                 "--duration", "0.3", "--quiet", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "emulator stopped (duration reached)" in text and "node 4:" in text
    report = json.loads(out.read_text())
    assert [n["node_id"] for n in report["nodes"]] == [1, 2, 3, 4]
    assert all(n["boots"] == 1 for n in report["nodes"])


def test_scan_with_nobody_on_the_bus(capsys):
    assert main(["scan", "--interface", "virtual", "--channel", "empty1", "--timeout", "0.2",
                 "--sdo-timeout", "0.1", "--nodes", "1,2", "--json"]) == 1
    result = json.loads(capsys.readouterr().out)
    assert [n["answered"] for n in result["nodes"]] == [False, False] and result["all_match"] is False
