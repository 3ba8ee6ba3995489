"""The robot in the Rerun recording: legs and platform as line strips, one row per cycle, at
the recorded pose; the blueprint shows them next to the error plots, the joint velocities, and
the pose split by unit."""

from __future__ import annotations

import numpy as np
from rerun.chunk import RrdReader

from dualv import kinematics as kin
from dualv.description import load_description
from rt_controller.telemetry.record import empty_records
from tools import mechanism as M
from tools import rerun_schema as S
from tools.recording import read_rrd, write_rrd

META = {"controller": "edcal", "scenario": "nominal", "rate_hz": 10000.0, "theta_lumped": [2.111, 0.016865]}


def _records_on_a_path(n: int) -> np.ndarray:
    """Records whose joints are the IK of a moving pose (measured) and of a nearby one (desired)."""
    geo = load_description().geometry()
    r = empty_records(n)
    r["cycle"] = np.arange(n)
    r["time"] = r["cycle"] * 1e-4
    t = np.linspace(0, 1, n)
    r["pose"] = np.stack([0.03 * np.sin(2 * np.pi * t), 0.02 * t, 0.05 * t], axis=1)
    r["pose_d"] = r["pose"] + np.array([1e-3, -1e-3, 0.01])
    for k in range(n):
        assert kin.ik(geo, r["pose"][k], r["q"][k]) == kin.IK_OK
        assert kin.ik(geo, r["pose_d"][k], r["q_d"][k]) == kin.IK_OK
    return r


def _strips(path, entity: str) -> tuple[np.ndarray, list]:
    cycles, strips = [], []
    for ch in RrdReader(path).stream():
        if ch.entity_path.lstrip("/") != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        cycles += rb.column(rb.schema.get_field_index(S.TIMELINE_CYCLE)).to_pylist()
        strips += rb.column(rb.schema.get_field_index("LineStrips2D:strips")).to_pylist()
    order = np.argsort(cycles)
    return np.asarray(cycles)[order], [strips[i] for i in order]


def test_the_mechanism_is_drawn_every_cycle_at_the_recorded_pose(tmp_path):
    n = 600
    recs = _records_on_a_path(n)
    path = write_rrd(recs, {**META, "description": load_description().name}, tmp_path / "m.rrd")
    geo = load_description().geometry()
    l2_mm, lp_mm = 1e3 * geo[kin.GEO_L2], 2e3 * geo[kin.GEO_HALF_PLATFORM]
    base = geo[kin.GEO_BASE : kin.GEO_BASE + 8].reshape(4, 2) * [1e3, -1e3]
    for legs_entity, platform_entity, pose in ((M.LEGS, M.PLATFORM, recs["pose"]),
                                               (M.LEGS_DESIRED, M.PLATFORM_DESIRED, recs["pose_d"])):
        cycles, legs = _strips(path, legs_entity)
        assert np.array_equal(cycles, recs["cycle"]), legs_entity  # one row per recorded cycle
        pts = np.asarray(legs, dtype=np.float64)  # (n, 4 legs, A B P, xy)
        assert pts.shape == (n, 4, 3, 2)
        assert np.allclose(pts[:, :, 0], base, atol=1e-3)  # legs start at their base joints
        assert np.allclose(np.linalg.norm(pts[:, :, 2] - pts[:, :, 1], axis=-1), l2_mm, atol=1e-2)  # closure
        cycles, platform = _strips(path, platform_entity)
        assert np.array_equal(cycles, recs["cycle"]), platform_entity
        bar = np.asarray(platform, dtype=np.float64)[:, 0]  # (n, 2 ends, xy)
        assert np.allclose(np.linalg.norm(bar[:, 1] - bar[:, 0], axis=-1), lp_mm, atol=1e-2)
        assert np.allclose(bar.mean(axis=1), pose[:, :2] * [1e3, -1e3], atol=1e-3)  # centred on x, y (y up)
        end = ((geo[kin.GEO_END : kin.GEO_END + 4] + 1) // 2).astype(int)  # s_i = -1: left end, +1: right end
        assert np.allclose(pts[:, :, 2], bar[:, end], atol=1e-2)  # each coupler ends where its leg holds the bar
    back, _meta = read_rrd(path)  # the split pose entities read back losslessly
    assert np.array_equal(back["pose"], recs["pose"]) and np.array_equal(back["pose_d"], recs["pose_d"])


def test_the_blueprint_shows_the_robot_joint_velocities_and_the_pose_by_unit(tmp_path):
    path = write_rrd(_records_on_a_path(20), META, tmp_path / "b.rrd")
    reader = RrdReader(path)
    views = []
    for ch in reader.stream(store=reader.blueprints()[0]):
        rb = ch.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            views += list(zip(rb.column("ViewBlueprint:class_identifier").to_pylist(),
                              rb.column("ViewBlueprint:space_origin").to_pylist()))
    views = {(kind[0], origin[0]) for kind, origin in views}
    assert ("2D", "mechanism") in views
    assert ("TimeSeries", "joints/q_dot") in views
    assert {("TimeSeries", "pose/xy"), ("TimeSeries", "pose/alpha")} <= views
    assert not any(origin in ("pose/measured", "pose/desired") for _kind, origin in views)


def test_no_geometry_no_mechanism_and_the_plots_are_unaffected(tmp_path):
    assert M.geometry_from_meta({"description": "another-robot"}) is None
    assert M.geometry_from_meta({"geometry": [1, 2]}) is None
    geo = load_description().geometry()
    assert np.array_equal(M.geometry_from_meta({"description": "x", "geometry": geo.tolist()}), geo)
    path = write_rrd(_records_on_a_path(50), {**META, "description": "another-robot"}, tmp_path / "n.rrd")
    entities = {ch.entity_path.lstrip("/") for ch in RrdReader(path).stream() if not ch.is_static}
    assert not entities & set(S.MECHANISM_ENTITIES) and "cartesian_error/xy" in entities


def test_recordings_from_before_the_pose_split_still_read(tmp_path, monkeypatch):
    recs = _records_on_a_path(30)
    with monkeypatch.context() as m:
        m.setattr(S, "RECORD_ENTITIES",
                  tuple(e for e in S.RECORD_ENTITIES if not e.path.startswith("pose/")) + S.LEGACY_ENTITIES)
        path = write_rrd(recs, META, tmp_path / "old.rrd")
    entities = {ch.entity_path.lstrip("/") for ch in RrdReader(path).stream()}
    assert "pose/measured" in entities and "pose/xy/measured" not in entities
    back, _meta = read_rrd(path)
    assert np.array_equal(back["pose"], recs["pose"]) and np.array_equal(back["pose_d"], recs["pose_d"])
