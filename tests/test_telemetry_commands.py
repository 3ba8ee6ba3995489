"""`edcal record` and `edcal view` as a user runs them (subprocesses), against a real publisher."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from edcal.cli import main
from rt_controller.telemetry.publisher import TelemetryPublisher
from rt_controller.telemetry.record import empty_records
from tools.recording import read_rrd

META = {"controller": "dcal", "scenario": "nominal", "rate_hz": 10000.0, "theta_lumped": [2.111, 0.016865]}


def _edcal(*args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "edcal", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def _finish(proc: subprocess.Popen, timeout: float = 60) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"edcal did not finish: {err}")
    return proc.returncode, out, err


def _records(n: int):
    r = empty_records(n)
    r["cycle"] = np.arange(n)
    r["time"] = r["cycle"] * 1e-4
    r["theta_hat"][:, 0] = np.linspace(0, 2, n)
    return r


def test_record_command_records_a_run_until_it_ends(tmp_path):
    ep = f"unixsock-stream/{tmp_path / 'z.sock'}"
    rrd = tmp_path / "run.rrd"
    proc = _edcal("record", "--rrd", str(rrd), "--robot", "t_cli", "--endpoint", ep, "--duration", "60", "--json")
    try:
        pub = TelemetryPublisher.start({"listen": [ep], "hold_until_subscriber_s": 30.0}, robot="t_cli", meta=META)
        recs = _records(2500)
        try:
            for k in range(len(recs)):
                pub.push(recs, k)
                if k % 100 == 99:
                    time.sleep(0.01)
        finally:
            stats = pub.close()
        code, out, err = _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert stats.published == 2500
    assert code == 0, err
    result = json.loads(out)
    assert result["reason"] == "ended" and result["rows_written"] == 2500
    assert result["loss"]["lost"] is False and result["open_with"] == f"rerun {rrd}"
    back, meta = read_rrd(rrd)
    assert np.array_equal(back["cycle"], recs["cycle"]) and meta["controller"] == "dcal"


def test_record_refuses_to_overwrite_and_bad_endpoints(tmp_path, capsys):
    existing = tmp_path / "x.rrd"
    existing.write_bytes(b"precious")
    assert main(["record", "--rrd", str(existing), "--duration", "1"]) == 2
    assert "exists" in capsys.readouterr().err and existing.read_bytes() == b"precious"
    assert main(["record", "--rrd", str(tmp_path / "y.txt"), "--duration", "1"]) == 2
    assert main(["record", "--rrd", str(tmp_path / "y.rrd"), "--endpoint", "localhost:7461", "--duration", "1"]) == 2
    assert "not a Zenoh endpoint" in capsys.readouterr().err
    assert main(["record", "--rrd", str(tmp_path / "y.rrd"), "--robot", "a/b", "--duration", "1"]) == 2


def _headless_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return env


def test_view_without_display_and_without_fallback_says_what_to_do(tmp_path):
    code, _out, err = _finish(_edcal("view", "--no-fallback", "--duration", "1", env=_headless_env()))
    assert code == 2
    assert "no display" in err and "--serve" in err and "edcal record" in err


def _listening(pid: int) -> list[tuple[str, int]]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            link = os.readlink(fd)
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    found = []
    for table, fam in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            p = line.split()
            if p[9] in inodes and p[3] == "0A":
                host, port = p[1].split(":")
                raw = bytes.fromhex(host)
                raw = raw[::-1] if fam == socket.AF_INET else b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
                found.append((socket.inet_ntop(fam, raw), int(port, 16)))
    return found


def test_view_falls_back_to_serving_on_loopback_without_a_display(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"unixsock-stream/{tmp_path / 'z.sock'}"
    proc = _edcal("view", "--endpoint", ep, "--port", str(port), "--duration", "4", "--linger", "0", "--json",
                  env=_headless_env())
    try:
        deadline = time.monotonic() + 30
        seen: list = []
        while time.monotonic() < deadline and proc.poll() is None:
            seen = _listening(proc.pid)
            if any(p == port for _ip, p in seen):
                break
            time.sleep(0.1)
        assert any(p == port for _ip, p in seen), f"the viewer server never listened on {port}: {seen}"
        assert all(ip in ("127.0.0.1", "::1", "::ffff:127.0.0.1") for ip, _p in seen), seen
        code, out, err = _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    result = json.loads(out)
    assert code == 1  # nothing was received: a non-zero status, with the reason in the summary
    assert result["served"] is True and result["viewer"] == f"rerun+http://127.0.0.1:{port}/proxy"
    assert any("no display" in n for n in result["notes"])
