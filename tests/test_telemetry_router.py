"""Telemetry through a Zenoh router, configured the way Zenoh spells it (``--zenoh-config``).

The router is a Zenoh session in router mode that the test opens itself, listening on
127.0.0.1 on a free port, multicast scouting and gossip off; every other session connects to
it as a client. Nothing leaves the machine; every session and process is closed by the test.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from edcal.cli import main
from rt_controller.telemetry.config import (
    BridgeEndpoints,
    TelemetryConfig,
    apply_publisher_arguments,
    make_zenoh_config,
    zenoh_config_tree,
)
from rt_controller.telemetry.publisher import TelemetryPublisher
from rt_controller.telemetry.wire import telemetry_key
from tools.recording import read_rrd
from test_telemetry_pipeline import start_bridge, synthetic_records
from user_errors import ConfigError

META = {"controller": "edcal", "scenario": "nominal", "rate_hz": 10000.0, "theta_lumped": [2.111, 0.016865]}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router(tmp_path: Path):
    """(router endpoint, path of a client configuration file that connects to it)."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = zenoh.open(make_zenoh_config(listen=[endpoint], connect=[], mode="router"))
    client = tmp_path / "client.json5"
    client.write_text(
        "// a client of the test's router: what a user writes to go through one\n"
        f'{{ mode: "client", connect: {{ endpoints: ["{endpoint}"] }}, scouting: {{ multicast: {{ enabled: false }} }}, }}\n'
    )
    try:
        yield endpoint, client
    finally:
        session.close()


def _wait_for_subscriber(client_config: Path, robot: str, timeout_s: float = 30.0) -> None:
    """Until the router knows a subscriber of the robot's telemetry (a probe session's
    publisher matches)."""
    probe = zenoh.open(make_zenoh_config(listen=[], connect=[], zenoh_config=str(client_config)))
    try:
        pub = probe.declare_publisher(telemetry_key(robot))
        deadline = time.monotonic() + timeout_s
        while not pub.matching_status.matching:
            assert time.monotonic() < deadline, "the recorder never subscribed through the router"
            time.sleep(0.02)
    finally:
        probe.close()


def test_one_publisher_two_recorders_through_a_router_lose_nothing(router, tmp_path):
    _endpoint, client = router
    robot = "t_router"
    n = 3000
    recs = synthetic_records(n)
    rrd_cli, rrd_lib = tmp_path / "cli.rrd", tmp_path / "lib.rrd"
    # recorder 1: the command, configured by the file alone
    rec = subprocess.Popen([sys.executable, "-m", "edcal", "record", "--rrd", str(rrd_cli), "--robot", robot,
                            "--zenoh-config", str(client), "--duration", "60", "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_subscriber(client, robot)
        # recorder 2: a bridge on its own session, from the same options
        _bridge, th, out = start_bridge(BridgeEndpoints.from_args(None, None, zenoh_config=str(client)), robot, rrd_lib)
        args = argparse.Namespace(zenoh_config=str(client), zenoh_mode=None, telemetry_listen=None,
                                  telemetry_connect=None, telemetry_robot=robot, no_telemetry=False)
        config = apply_publisher_arguments(TelemetryConfig(hold_until_subscriber_s=20.0), args)
        pub = TelemetryPublisher.start(config, meta=META)
        try:
            assert pub.publisher_status() == "ready"
            for k in range(n):
                assert pub.push(recs, k)
                if k % 50 == 49:
                    time.sleep(0.005)
        finally:
            stats = pub.close()
        th.join(30)
        out_cli, err_cli = rec.communicate(timeout=60)
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.communicate()
    assert (stats.pushed, stats.published, stats.dropped, stats.errors) == (n, n, 0, 0)
    assert rec.returncode == 0, err_cli
    cli = json.loads(out_cli)
    assert cli["reason"] == "ended" and cli["rows_written"] == n and cli["loss"]["lost"] is False
    assert "error" not in out, out.get("error")
    lib = out["result"]
    assert lib.reason == "ended" and lib.rows_written == n and not lib.loss.lost
    assert lib.loss.batches == stats.batches and lib.loss.batches_missing == 0
    for path in (rrd_cli, rrd_lib):
        back, meta = read_rrd(path)
        assert np.array_equal(back["cycle"], recs["cycle"]) and meta["controller"] == "edcal"
        assert np.array_equal(back["q"], recs["q"])


def test_a_file_wins_over_the_defaults_and_options_win_over_the_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17447"] } }')
    from rt_controller.telemetry.config import load_zenoh_config_file

    tree = zenoh_config_tree(listen=["tcp/127.0.0.1:7461"], connect=[], file_tree=load_zenoh_config_file(str(f)))
    assert tree["mode"] == "client" and tree["connect"]["endpoints"] == ["tcp/127.0.0.1:17447"]
    assert tree["listen"]["endpoints"] == []  # a client listens nowhere
    assert tree["scouting"]["multicast"]["enabled"] is False and tree["scouting"]["gossip"]["enabled"] is False
    tree = zenoh_config_tree(listen=[], connect=["tcp/127.0.0.1:1"], mode="peer", explicit=("mode", "connect"),
                             file_tree=load_zenoh_config_file(str(f)))
    assert tree["mode"] == "peer" and tree["connect"]["endpoints"] == ["tcp/127.0.0.1:1"]
    # the option alone: a client of a router, listening nowhere
    args = argparse.Namespace(zenoh_config=None, zenoh_mode="client", telemetry_listen=None,
                              telemetry_connect=["tcp/127.0.0.1:17447"], telemetry_robot=None, no_telemetry=False)
    cfg = apply_publisher_arguments(TelemetryConfig(), args)
    assert cfg.zenoh_tree()["mode"] == "client" and cfg.zenoh_tree()["listen"]["endpoints"] == []
    with pytest.raises(ConfigError, match="client"):
        apply_publisher_arguments(TelemetryConfig(), argparse.Namespace(zenoh_mode="client"))


@pytest.mark.parametrize("text, message", [
    ("{ mode: 'client', ", "not a JSON5 Zenoh configuration"),
    ("{ mode: 'satellite' }", "mode 'satellite'"),
    ("[1, 2]", "is an object"),
    ("{ connect: { endpoints: ['127.0.0.1:7447'] } }", "not a Zenoh endpoint"),
    ("{ mode: 'client' }", "needs the endpoint of a router"),
])
def test_a_bad_zenoh_config_file_is_one_line_and_status_2(tmp_path, capsys, text, message):
    f = tmp_path / "bad.json5"
    f.write_text(text)
    assert main(["record", "--rrd", str(tmp_path / "x.rrd"), "--zenoh-config", str(f), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["record", "--rrd", str(tmp_path / "x.rrd"), "--zenoh-config", str(tmp_path / "none.json5"),
                 "--duration", "1"]) == 2
    assert "No such file" in capsys.readouterr().err


def test_demo_gives_the_zenoh_options_to_both_children(tmp_path, capsys):
    from edcal.commands.demo import _zenoh_argv

    f = tmp_path / "client.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17447"] } }')
    assert _zenoh_argv(argparse.Namespace(zenoh_config=str(f), zenoh_mode=None)) == ["--zenoh-config", str(f)]
    assert _zenoh_argv(argparse.Namespace(zenoh_config=None, zenoh_mode=None)) == []  # the demo's own loopback port
    assert main(["demo", "--zenoh-mode", "client", "--duration", "1"]) == 2
    assert "--zenoh-config" in capsys.readouterr().err
