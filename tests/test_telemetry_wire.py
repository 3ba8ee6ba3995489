"""Telemetry wire format, run header, configuration and the shared-memory ring (no Zenoh)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from user_errors import ConfigError
from rt_controller.telemetry import ring as R
from rt_controller.telemetry import wire
from rt_controller.telemetry.config import (
    BridgeEndpoints,
    TelemetryConfig,
    add_publisher_arguments,
    apply_publisher_arguments,
    endpoint_is_local,
    zenoh_config_json,
)
from rt_controller.telemetry.record import CYCLE_DTYPE, empty_records
from rt_controller.telemetry.wire import BatchHeader
from tools.loss_accounting import LossAccounting


def _rows(n: int, first: int = 0) -> np.ndarray:
    r = empty_records(n)
    r["cycle"] = np.arange(first, first + n)
    r["time"] = r["cycle"] * 1e-4
    r["q"] = np.arange(4 * n, dtype=float).reshape(n, 4)
    r["period_us"] = 100.0
    return r


# ------------------------------------------------------------------------------ wire
def test_batch_round_trip_keeps_every_byte_and_header_field():
    rows = _rows(7, first=1234)
    payload = wire.encode_batch(rows, run_id=99, batch_seq=5, ring_dropped=3)
    h = wire.decode_header(payload)
    assert (h.run_id, h.batch_seq, h.first_cycle, h.count, h.row_size, h.ring_dropped) == (99, 5, 1234, 7, CYCLE_DTYPE.itemsize, 3)
    assert h.schema_hash == wire.schema_hash(CYCLE_DTYPE)
    back = wire.decode_rows(payload, h, CYCLE_DTYPE)
    assert back.tobytes() == rows.tobytes()
    assert len(payload) == wire.HEADER_SIZE + 7 * CYCLE_DTYPE.itemsize


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda b: b"XXXX" + b[4:], "magic"),
        (lambda b: b[:4] + (9).to_bytes(2, "little") + b[6:], "version"),
        (lambda b: b[:-1], "size mismatch"),
        (lambda b: b[:10], "shorter"),
    ],
)
def test_bad_batches_are_rejected_with_a_reason(mutate, message):
    payload = wire.encode_batch(_rows(3), run_id=1, batch_seq=0)
    with pytest.raises(wire.WireFormatError, match=message):
        wire.decode_header(mutate(payload))


def test_schema_hash_is_stable_across_rebuilds_and_sensitive_to_layout():
    rebuilt = wire.dtype_from_schema(json.loads(json.dumps(wire.schema_fields(CYCLE_DTYPE))))
    assert rebuilt == CYCLE_DTYPE
    assert wire.schema_hash(rebuilt) == wire.schema_hash(CYCLE_DTYPE)
    extended = np.dtype(CYCLE_DTYPE.descr + [("extra", "<f8")])
    renamed = np.dtype([("cyc" if n == "cycle" else n, CYCLE_DTYPE.fields[n][0]) for n in CYCLE_DTYPE.names])
    assert len({wire.schema_hash(CYCLE_DTYPE), wire.schema_hash(extended), wire.schema_hash(renamed)}) == 3


def test_run_meta_carries_schema_and_rejects_bad_content():
    meta = wire.make_run_meta({"controller": "edcal", "rate_hz": 10000, "theta_lumped": [2.111, 0.016865]}, robot="dualv")
    assert wire.decode_meta(wire.encode_meta(meta)) == meta
    assert meta["schema"]["hash"] == f"{wire.schema_hash():016x}"
    assert meta["schema"]["units"]["torque"] == "N m"
    with pytest.raises(ValueError, match="theta_lumped"):
        wire.make_run_meta({"theta_lumped": [1.0]}, robot="dualv")
    with pytest.raises(ValueError, match="rate_hz"):
        wire.make_run_meta({"rate_hz": -1}, robot="dualv")
    with pytest.raises(ValueError, match="JSON"):
        wire.make_run_meta({"x": object()}, robot="dualv")
    with pytest.raises(ValueError, match="filled in"):
        wire.make_run_meta({"schema": 1}, robot="dualv")


@pytest.mark.parametrize("name", ["dual/v", "a*", "", "x" * 65, "$robot"])
def test_robot_names_that_would_break_key_expressions_are_refused(name):
    with pytest.raises(ValueError, match="key expression"):
        wire.telemetry_key(name)


def test_key_expressions():
    assert wire.telemetry_key("dualv") == "edcal/dualv/telemetry"
    assert wire.meta_key("dualv") == "edcal/dualv/meta"


# ------------------------------------------------------------------------------ config
def test_default_zenoh_config_is_loopback_peer_without_scouting():
    cfg = TelemetryConfig()
    assert cfg.listen == ("tcp/127.0.0.1:7461",) and cfg.connect == ()
    assert all(endpoint_is_local(e) for e in cfg.listen)
    js = zenoh_config_json(listen=cfg.listen, connect=cfg.connect)
    assert json.loads(js["listen/endpoints"]) == ["tcp/127.0.0.1:7461"]
    assert js["scouting/multicast/enabled"] == "false" and js["scouting/gossip/enabled"] == "false"
    assert BridgeEndpoints().connect == ("tcp/127.0.0.1:7461",) and BridgeEndpoints().listen == ()


@pytest.mark.parametrize(
    "table, message",
    [
        ({"listen": "tcp/127.0.0.1:1"}, "must be a list"),
        ({"listen": ["127.0.0.1:7461"]}, "not a Zenoh endpoint"),
        ({"listen": ["http/x:1"]}, "protocol"),
        ({"listen": [], "connect": []}, "no bridge could ever reach"),
        ({"ring_capacity": 1000}, "power of two"),
        ({"batch_rows": 0}, "batch_rows"),
        ({"flush_interval_s": 0}, "flush_interval_s"),
        ({"robot": "a/b"}, "robot"),
        ({"enabled": "yes"}, "true or false"),
        ({"bogus": 1}, "unknown key"),
    ],
)
def test_bad_telemetry_tables_say_what_is_wrong(table, message):
    with pytest.raises(ConfigError, match=message):
        TelemetryConfig.from_mapping(table)


def test_toml_table_overrides_defaults():
    cfg = TelemetryConfig.from_mapping({"robot": "bench", "listen": ["unixsock-stream//tmp/x.sock"], "batch_rows": 50,
                                        "ring_capacity": 1024, "flush_interval_s": 1})
    assert (cfg.robot, cfg.listen, cfg.batch_rows, cfg.ring_capacity, cfg.flush_interval_s) == (
        "bench", ("unixsock-stream//tmp/x.sock",), 50, 1024, 1.0)


@pytest.mark.parametrize("ep, local", [("tcp/127.0.0.1:1", True), ("tcp/[::1]:1", True), ("tcp/localhost:1", True),
                                       ("unixsock-stream//tmp/a", True), ("tcp/0.0.0.0:1", False),
                                       ("tcp/[::]:1", False), ("tcp/192.168.1.2:1", False)])
def test_endpoint_locality(ep, local):
    assert endpoint_is_local(ep) is local


# ------------------------------------------------------------------------------ ring
def _ring(capacity: int):
    buf = bytearray(R.ring_bytes(capacity, CYCLE_DTYPE))
    R.init_ring(buf, capacity, CYCLE_DTYPE)
    return R.RingWriter(buf, CYCLE_DTYPE), R.RingReader(buf, CYCLE_DTYPE)


def test_ring_hands_rows_over_in_order_across_wraparound():
    w, r = _ring(16)
    src = _rows(100)
    out = empty_records(16)
    got = []
    for k in range(100):
        if k % 2:
            assert w.push(src, k)
        else:
            row = w.next_row()  # the loop fills fields in place
            for name in CYCLE_DTYPE.names:
                row[name] = src[k][name]
            assert w.commit()
        if k % 5 == 4:  # consumer drains in odd-sized bites, so reads wrap
            n = r.read_into(out, 6)
            got.append(out[:n].copy())
    while (n := r.read_into(out, 16)):
        got.append(out[:n].copy())
    back = np.concatenate(got)
    assert back.tobytes() == src.tobytes()
    assert w.dropped == 0


def test_full_ring_drops_new_rows_counts_them_and_keeps_old_ones_intact():
    w, r = _ring(8)
    src = _rows(20)
    results = [w.push(src, k) for k in range(10)]
    assert results == [True] * 8 + [False] * 2
    row = w.next_row()  # full: a scratch row the loop may still write
    row["cycle"] = -1
    assert w.commit() is False
    assert w.dropped == 3 and r.dropped == 3
    out = empty_records(8)
    assert r.read_into(out, 8) == 8
    assert list(out["cycle"]) == list(range(8))
    assert w.push(src, 10)  # room again once the consumer moved on
    assert r.read_into(out, 8) == 1 and out["cycle"][0] == 10


def test_push_refuses_arrays_of_another_layout():
    w, _ = _ring(8)
    with pytest.raises(TypeError, match="telemetry dtype"):
        w.push(np.zeros(4), 0)


def test_block_push_stores_what_fits():
    w, r = _ring(8)
    assert w.push_rows(_rows(5)) == 5
    assert w.push_rows(_rows(5, first=5)) == 3
    out = empty_records(8)
    assert r.read_into(out, 8) == 8 and list(out["cycle"]) == list(range(8))


def test_command_line_overrides_of_the_publisher_config():
    p = argparse.ArgumentParser()
    add_publisher_arguments(p)
    base = TelemetryConfig()
    cfg = apply_publisher_arguments(base, p.parse_args(["--telemetry-listen", "unixsock-stream//tmp/a.sock"]))
    assert cfg.listen == ("unixsock-stream//tmp/a.sock",) and cfg.connect == ()
    cfg = apply_publisher_arguments(base, p.parse_args(["--telemetry-connect", "tcp/127.0.0.1:7447"]))
    assert cfg.listen == () and cfg.connect == ("tcp/127.0.0.1:7447",)
    assert apply_publisher_arguments(base, p.parse_args(["--no-telemetry"])).enabled is False
    assert apply_publisher_arguments(base, p.parse_args([])) == base
    with pytest.raises(ConfigError, match="not a Zenoh endpoint"):
        apply_publisher_arguments(base, p.parse_args(["--telemetry-listen", "7461"]))


def test_cycles_the_controller_skipped_are_not_counted_as_loss():
    def header(seq, dropped=0):
        return BatchHeader(version=1, header_size=64, schema_hash=0, run_id=1, batch_seq=seq, first_cycle=0, count=0, row_size=380, ring_dropped=dropped)

    acc = LossAccounting()
    acc.observe(header(0), np.array([0, 1, 2, 3]))
    acc.observe(header(1), np.array([4, 5, 9, 10]))  # the loop skipped cycles 6..8 (overrun)
    acc.observe(header(2), np.array([14, 15]))  # skipped 11..13
    assert (acc.cycles_skipped, acc.cycles_missing, acc.lost) == (6, 0, False)
    assert "6 cycles skipped by the controller" in acc.summary() and "nothing lost" in acc.summary()
    acc.observe(header(4), np.array([30, 31]))  # batch 3 never arrived: its rows are lost
    assert acc.batches_missing == 1 and acc.cycles_missing == 14 and acc.lost
    acc.observe(header(5, dropped=2), np.array([32, 35]))  # the ring dropped 2 rows: 2 of the 2-cycle gap are loss
    assert acc.cycles_missing == 16 and acc.cycles_skipped == 6
