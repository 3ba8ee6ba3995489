"""uvcan inside python-can's own programs: entry point, ``can.logger``, ``can.viewer``.

Each program runs as a subprocess of the test (it inherits $UVCAN_DIR from the
``uvcan_channel`` fixture) and is stopped by its handle.
"""

from __future__ import annotations

import fcntl
import os
import pty
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from importlib.metadata import entry_points
from pathlib import Path

import can

from drivers.uvcan import UVCanBus

REPO = Path(__file__).resolve().parents[1]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO))


def wait_for_peers(bus: can.BusABC, count: int, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while bus.stats.peers < count:
        assert proc.poll() is None, f"program exited early with status {proc.returncode}"
        assert time.monotonic() < deadline, "program never joined the channel"
        time.sleep(0.02)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=5)


def test_entry_point_resolves_to_uvcan_bus(uvcan_channel):
    names = {ep.name: ep.value for ep in entry_points(group="can.interface")}
    assert names.get("uvcan") == "drivers.uvcan:UVCanBus"
    with can.Bus(interface="uvcan", channel=uvcan_channel) as bus:
        assert isinstance(bus, UVCanBus)
        assert bus.channel == uvcan_channel
        assert uvcan_channel in str(bus)
    # Options python-can's command line tools pass along are accepted.
    with can.Bus(interface="uvcan", channel=uvcan_channel, bitrate=1_000_000, fd=True,
                 data_bitrate=5_000_000, single_handle=True) as bus:
        assert bus.protocol == can.CanProtocol.CAN_FD


def test_can_logger_records_frames_sent_by_another_process(uvcan_channel, tmp_path):
    log_file = tmp_path / "capture.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "uvcan", "-c", uvcan_channel, "-f", str(log_file)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=_env(),
        cwd=REPO,
    )
    try:
        with can.Bus(interface="uvcan", channel=uvcan_channel) as bus:
            wait_for_peers(bus, 1, proc)
            sent = [
                can.Message(arbitration_id=0x080, is_extended_id=False),
                can.Message(arbitration_id=0x281, is_extended_id=False, data=bytes(range(8))),
                can.Message(arbitration_id=0x1ABCDE0F, is_extended_id=True, data=b"\xde\xad"),
                can.Message(arbitration_id=0x301, is_extended_id=False, is_fd=True, bitrate_switch=True,
                            data=bytes(range(16))),
            ]
            for msg in sent:
                bus.send(msg)
            # Wait until the logger has read every frame (nothing left in its queue), give
            # it a moment to write them, then stop it like a user does (Ctrl-C).
            deadline = time.monotonic() + 20
            while any(bus.tx_backlog().values()):
                assert time.monotonic() < deadline, "can.logger stopped reading"
                time.sleep(0.02)
            assert bus.stats.tx_dropped == 0
            time.sleep(0.2)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=20)
    finally:
        stop(proc)
    assert proc.returncode == 0, out.decode(errors="replace")
    assert b"Connected to UVCanBus" in out
    logged = list(can.LogReader(str(log_file)))
    assert [(m.arbitration_id, m.is_extended_id, m.is_fd, bytes(m.data)) for m in logged] == [
        (m.arbitration_id, m.is_extended_id, m.is_fd, bytes(m.data)) for m in sent
    ]


def test_can_viewer_starts_shows_a_frame_and_quits(uvcan_channel):
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    env = dict(_env(), TERM="xterm")
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.viewer", "-i", "uvcan", "-c", uvcan_channel],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=env,
        cwd=REPO,
        close_fds=True,
    )
    os.close(slave)
    screen = bytearray()

    def pump(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ready, _, _ = select.select([master], [], [], 0.05)
            if ready:
                try:
                    screen.extend(os.read(master, 65536))
                except OSError:
                    return

    try:
        with can.Bus(interface="uvcan", channel=uvcan_channel) as bus:
            deadline = time.monotonic() + 20
            while bus.stats.peers < 1:
                assert proc.poll() is None, screen.decode(errors="replace")
                assert time.monotonic() < deadline, "can.viewer never joined the channel"
                pump(0.05)
            bus.send(can.Message(arbitration_id=0x5A5, is_extended_id=False, data=b"\x12\x34"))
            end = time.monotonic() + 20
            while b"5A5" not in screen.upper() and time.monotonic() < end:
                pump(0.1)
            assert b"5A5" in screen.upper(), "the frame never showed up on the viewer's screen"
            os.write(master, b"q")
            end = time.monotonic() + 20
            while proc.poll() is None and time.monotonic() < end:
                pump(0.1)
        assert proc.returncode == 0, screen.decode(errors="replace")
    finally:
        stop(proc)
        os.close(master)
