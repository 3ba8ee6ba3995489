"""write_rrd / read_rrd, the Rerun layout, the bridge's loss accounting (no Zenoh)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from rerun.chunk import RrdReader

from user_errors import UserError
from rt_controller.telemetry import wire
from rt_controller.telemetry.record import CYCLE_DTYPE, empty_records
from tools import recording as rec
from tools import rerun_schema as S
from tools.loss_accounting import LossAccounting
from tools.recording import read_rrd, rerun_executable, write_rrd

META = {"controller": "dcal", "scenario": "payload", "rate_hz": 10000.0, "theta_lumped": [6.111, 0.041865]}


def records(n: int, dtype=CYCLE_DTYPE, first: int = 0) -> np.ndarray:
    r = np.zeros(n, dtype=dtype)
    r["cycle"] = np.arange(first, first + n)
    r["time"] = r["cycle"] * 1e-4
    rng = np.random.default_rng(7)
    for name in dtype.names:
        if name not in ("cycle", "time"):
            r[name] = rng.standard_normal(r[name].shape).astype(r[name].dtype)
    return r


def test_write_read_round_trip_is_lossless(tmp_path):
    recs = records(12_345, first=3)
    path = write_rrd(recs, META, tmp_path / "sim.rrd")
    back, meta = read_rrd(path)
    assert back.dtype == CYCLE_DTYPE and len(back) == len(recs)
    for name in CYCLE_DTYPE.names:
        if name == "time":  # stored on a 1 ns timeline
            assert np.max(np.abs(back[name] - recs[name])) < 1e-9
        else:
            assert np.array_equal(back[name], recs[name]), name
    for k in ("controller", "scenario", "rate_hz", "theta_lumped"):
        assert meta[k] == META[k]
    assert meta["schema"]["hash"] == f"{wire.schema_hash():016x}"
    assert meta["bridge"]["cycles"] == len(recs)


def test_recording_passes_rerun_verify_and_has_the_documented_entities(tmp_path):
    recs = records(2000)
    path = write_rrd(recs, META, tmp_path / "v.rrd")
    exe = rerun_executable()
    assert exe is not None
    res = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    rows: dict[str, int] = {}
    for ch in RrdReader(path).stream():
        if not ch.is_static:
            rows[ch.entity_path.lstrip("/")] = rows.get(ch.entity_path.lstrip("/"), 0) + ch.num_rows
    for p in S.PER_CYCLE_ENTITIES:
        assert rows.get(p) == 2000, p
    for p in S.LUMPED_ENTITIES:
        assert rows.get(p, 0) >= 2
    assert RrdReader(path).blueprints(), "the paper-style blueprint is stored with the recording"


def test_derived_error_entities_are_pose_minus_desired_in_mm_and_deg(tmp_path):
    recs = records(500)
    recs["pose"] = 0.0
    recs["pose_d"] = 0.0
    recs["pose"][:, 0] = 1e-3  # e_x = +1 mm
    recs["pose_d"][:, 1] = 2e-3  # e_y = -2 mm
    recs["pose"][:, 2] = np.radians(0.5)  # e_alpha = +0.5 deg
    path = write_rrd(recs, META, tmp_path / "e.rrd")
    vals = {}
    for ch in RrdReader(path).stream():
        ep = ch.entity_path.lstrip("/")
        if ep in (S.ERROR_XY_ENTITY, S.ERROR_ALPHA_ENTITY) and not ch.is_static:
            rb = ch.to_record_batch()
            col = rb.column(rb.schema.get_field_index("Scalars:scalars"))
            vals.setdefault(ep, []).append(col.flatten().to_numpy(zero_copy_only=False).reshape(ch.num_rows, -1))
    xy = np.concatenate(vals[S.ERROR_XY_ENTITY])
    a = np.concatenate(vals[S.ERROR_ALPHA_ENTITY])
    assert np.allclose(xy, [1.0, -2.0]) and np.allclose(a, 0.5)


def test_unknown_record_fields_are_kept_under_extra(tmp_path):
    dt = np.dtype(CYCLE_DTYPE.descr + [("friction_hat", "<f8", (4,)), ("mode", "<i4")])
    recs = records(300, dtype=dt)
    back, meta = read_rrd(write_rrd(recs, META, tmp_path / "x.rrd"))
    assert back.dtype == dt
    assert np.array_equal(back["friction_hat"], recs["friction_hat"])
    assert np.array_equal(back["mode"], recs["mode"])


def test_read_rrd_explains_what_is_wrong(tmp_path):
    with pytest.raises(UserError, match="no such recording"):
        read_rrd(tmp_path / "missing.rrd")
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording at all")
    with pytest.raises(UserError, match="not a readable Rerun recording|holds no recording"):
        read_rrd(junk)
    with pytest.raises(UserError, match=".rrd"):
        write_rrd(records(3), META, tmp_path / "wrong.txt")


# ------------------------------------------------------------------------------ loss accounting
def _header(seq: int, first: int, count: int, dropped: int = 0) -> wire.BatchHeader:
    return wire.BatchHeader(1, wire.HEADER_SIZE, 0, 1, seq, first, count, CYCLE_DTYPE.itemsize, dropped)


def test_loss_accounting_counts_batch_and_cycle_gaps():
    loss = LossAccounting()
    assert loss.observe(_header(0, 0, 100), np.arange(0, 100))
    assert loss.observe(_header(1, 100, 100), np.arange(100, 200))
    assert not loss.lost
    assert loss.observe(_header(3, 300, 100), np.arange(300, 400))  # batch 2 lost
    cyc = np.concatenate([np.arange(400, 450), np.arange(460, 510)])  # 10 cycles dropped at the ring
    assert loss.observe(_header(4, 400, 100, dropped=10), cyc)
    assert not loss.observe(_header(4, 400, 100), cyc)  # duplicate ignored
    loss.expected_last_batch_seq = 6
    loss.finish()  # batches 5 and 6 announced by the end header never came
    d = loss.to_dict()
    assert d["lost"] is True
    assert (d["batches"], d["rows"], d["out_of_order"]) == (4, 400, 1)
    assert (d["batch_gaps"], d["batches_missing"]) == (2, 3)
    assert (d["cycle_gaps"], d["cycles_missing"], d["ring_dropped"]) == (2, 110, 10)
    assert "LOSS" in loss.summary()
    json.dumps(d)


def test_late_join_is_not_a_gap():
    loss = LossAccounting()
    loss.observe(_header(40, 4000, 100), np.arange(4000, 4100))
    loss.observe(_header(41, 4100, 100), np.arange(4100, 4200))
    assert not loss.lost and loss.first_batch_seq == 40
    assert "joined late" in loss.summary()


def test_series_names_match_field_widths():
    recs = empty_records(1)
    for e in S.record_entities(CYCLE_DTYPE):
        width = len(e.index) if e.index is not None else max(1, int(np.prod(recs[e.field].shape[1:])))
        assert len(e.names) == width, e.path


def test_rerun_analytics_are_turned_off_through_rerun_own_switch(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    assert rec.disable_rerun_analytics() is True
    cfg = json.loads((tmp_path / "cfg" / "rerun" / "analytics.json").read_text())
    assert cfg["analytics_enabled"] is False
    assert rec.viewer_environment()["CI"] == "1"
