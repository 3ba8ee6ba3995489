"""Drives spread over several buses (a channel per drive group): one SYNC per bus, feedback in
joint order, commands to the right drive on the right bus."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import uuid

import can
import numpy as np
import pytest

from rt_controller.hardware.base import JointScaling
from rt_controller.hardware.can import CanHardware, CanOptions

CPR = 1_280_000


@pytest.fixture
def two_buses(uvcan_dir, tmp_path, processes):
    """Two uvcan channels, each with an emulator (bench plant) for half of the drives (stopped by
    the ``processes`` fixture)."""
    channels = ["a" + uuid.uuid4().hex[:6], "b" + uuid.uuid4().hex[:6]]
    procs = processes
    reports = []
    for channel, nodes in zip(channels, ("1,2", "3,4")):
        report = tmp_path / f"{channel}.json"
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "edcal", "emulate", "--interface", "uvcan", "--channel", channel, "--lockstep",
             "--plant", "bench", "--nodes", nodes, "--quiet", "--json", str(report)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))  # fmt: skip
        reports.append(report)
    buses = [can.Bus(interface="uvcan", channel=c) for c in channels]
    yield buses, procs, reports
    for b in buses:
        b.shutdown()


def test_four_drives_on_two_buses(two_buses):
    buses, procs, reports = two_buses
    hw = CanHardware(buses, JointScaling(CPR, [0] * 4, [1] * 4), 10000.0, CanOptions(lockstep=True))
    assert hw.groups == [(1, 2), (3, 4)]
    hw.configure()
    hw.activate()
    torque = np.array([1.0, 0.0, -1.0, 0.5])
    for _ in range(200):
        q, _ = hw.read()
        hw.write(torque)
    q, q_dot = hw.read()
    hw.deactivate()
    hw.close()
    # each joint moved the way its own command pushed it: the torques reached the right drives
    assert q[0] > 1e-4 and q[2] < -1e-4 and q[3] > 1e-4
    assert abs(q[1]) < 1e-5
    assert np.sign(q_dot[[0, 2, 3]]).tolist() == [1.0, -1.0, 1.0]
    for p in procs:
        p.send_signal(signal.SIGTERM)
        assert p.wait(20) == 0
    syncs = [json.loads(r.read_text())["syncs"] for r in reports]
    # one SYNC per bus and cycle (plus the enable sequence's): both buses saw the same count
    assert syncs[0] == syncs[1] and syncs[0] >= 201


def test_drive_groups_must_cover_every_joint_once():
    with pytest.raises(ValueError, match="must hold each of the nodes"):
        CanHardware([object(), object()], JointScaling(CPR, [0] * 4, [1] * 4), 1000.0, CanOptions(groups=[(1, 2), (2, 3)]))
    with pytest.raises(ValueError, match="2 buses but 1 drive groups"):
        CanHardware([object(), object()], JointScaling(CPR, [0] * 4, [1] * 4), 1000.0, CanOptions(groups=[(1, 2, 3, 4)]))
