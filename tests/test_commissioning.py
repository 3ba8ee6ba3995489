"""Commissioning (``edcal run --torque-off``) on the bus: it never sends an enable command or a
torque, and the pose it reports follows the robot."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
from pathlib import Path

import can
import pytest

from dualv.description import default_description_path

ENABLE_COMMANDS = {0x06, 0x07, 0x0F}  # shutdown, switch on, enable operation (CiA 402)


def robot_standing_elsewhere(tmp_path: Path) -> Path:
    """The default robot, standing at (12 mm, -7 mm, 3 deg) instead of home."""
    text = default_description_path().read_text()
    text = text.replace(
        'home_pose = { value = [0.0, 0.0, 0.0], unit = "m, m, rad"',
        f'home_pose = {{ value = [0.012, -0.007, {math.radians(3.0)!r}], unit = "m, m, rad"',
    )
    path = tmp_path / "elsewhere.toml"
    path.write_text(text)
    return path


class Sniffer(threading.Thread):
    """Every frame on the channel, from a third node."""

    def __init__(self, channel: str):
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="uvcan", channel=channel)
        self.frames: list[can.Message] = []
        self.stop = threading.Event()

    def run(self):
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.frames.append(msg)

    def close(self):
        self.stop.set()
        self.join(5)
        self.bus.shutdown()


def test_commissioning_never_enables_nor_commands_and_follows_the_robot(processes, uvcan_channel, tmp_path):
    sniffer = Sniffer(uvcan_channel)
    sniffer.start()
    emu_report = tmp_path / "emulator.json"
    emu = subprocess.Popen(
        [sys.executable, "-m", "edcal", "emulate", "--interface", "uvcan", "--channel", uvcan_channel, "--lockstep", "--quiet",
         "--robot", str(robot_standing_elsewhere(tmp_path)), "--json", str(emu_report)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    processes.append(emu)
    out = tmp_path / "commission.json"
    run = subprocess.run(
        [sys.executable, "-m", "edcal", "run", "--interface", "uvcan", "--channel", uvcan_channel, "--torque-off",
         "--rate", "1000", "--duration", "1", "--no-telemetry", "--json", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    emu.send_signal(signal.SIGTERM)
    emu.wait(20)
    sniffer.close()
    result = json.loads(out.read_text())

    # what the controller said on the bus: SYNC, NMT, SDO configuration; never an RPDO, never
    # a controlword that enables, never a torque
    rpdo1 = [m for m in sniffer.frames if 0x201 <= m.arbitration_id <= 0x204]
    assert rpdo1 == []
    sdo_requests = [m for m in sniffer.frames if 0x601 <= m.arbitration_id <= 0x604 and len(m.data) == 8]
    for m in sdo_requests:
        index = int.from_bytes(m.data[1:3], "little")
        is_download = (m.data[0] >> 5) == 1
        assert not (is_download and index in (0x6040, 0x2071, 0x6071)), f"SDO write to 0x{index:04X}: {m}"
    syncs = [m for m in sniffer.frames if m.arbitration_id == 0x080]
    assert len(syncs) >= 500  # it did read the encoders, at 1 kHz for a second
    assert result["command_frames_sent"] == 0
    nodes = json.loads(emu_report.read_text())["nodes"]
    assert all(n["cia402_state"] == "SWITCH_ON_DISABLED" for n in nodes), nodes
    assert all(not n["faults"] for n in nodes)

    # the model follows the robot: FK of the encoders is where the emulated robot stands
    x, y, a = result["pose_mm_deg"]
    assert (x, y, a) == pytest.approx((12.0, -7.0, 3.0), abs=0.01)
    assert result["fk_failures"] == 0


def robot_with_offsets(tmp_path: Path, offsets) -> Path:
    from edcal.commands.home import with_offsets

    path = tmp_path / "wired.toml"
    path.write_text(with_offsets(default_description_path().read_text(), offsets))
    return path


def test_homing_finds_the_offsets_and_the_check_confirms_them(processes, uvcan_channel, tmp_path):
    # the emulated drives count from an arbitrary zero, as incremental encoders do after power-up
    true_offsets = [123_456, -20_000, 3_000, -999_999]
    emu = subprocess.Popen(
        [sys.executable, "-m", "edcal", "emulate", "--interface", "uvcan", "--channel", uvcan_channel, "--lockstep", "--quiet",
         "--robot", str(robot_with_offsets(tmp_path, true_offsets))],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    processes.append(emu)

    def home(*extra):
        return subprocess.run([sys.executable, "-m", "edcal", "home", "--interface", "uvcan", "--channel", uvcan_channel, "--pose", "0,0,0", "--json", *extra],
                              capture_output=True, text=True, timeout=120)  # fmt: skip

    # the shipped description (offsets 0) is wrong for these drives
    check = home("--check")
    assert check.returncode == 1, check.stderr
    assert json.loads(check.stdout)["current_offsets_ok"] is False
    # homing at the reference pose finds the drives' offsets and writes them
    new_file = tmp_path / "homed.toml"
    found = home("--write", str(new_file))
    assert found.returncode == 0, found.stderr
    assert json.loads(found.stdout)["new_offsets"] == true_offsets
    # and the check with the new description passes
    again = home("--check", "--robot", str(new_file))
    assert again.returncode == 0, again.stderr
    result = json.loads(again.stdout)
    assert result["current_offsets_ok"] is True
    assert max(abs(v) for v in result["error_mm_deg"][:2]) < 0.005
