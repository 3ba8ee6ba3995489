"""The emulator's SYNC timing histograms (plant_emulator.report.SyncTiming): what a run's report
says about its SYNCs, checked against the histogram's definition computed here directly."""

from __future__ import annotations

import math

import numpy as np

from plant_emulator.report import LatencyHistogram, SyncTiming


def reference_summary(us: list[float]) -> dict:
    """Bins of 0.25 us up to 2 ms, of 25 us up to 200 ms, one overflow bin; a percentile is the
    upper edge of the bin holding its rank (at most the maximum); a duration <= 0 is binned first."""
    if not us:
        return {"n": 0, "mean": 0.0, "p50": 0.0, "p90": 0.0, "p99": 0.0, "p99_9": 0.0, "max": 0.0}
    edges = []
    for u in us:
        if u < 2000.0:
            edges.append(((int(u * 4.0) if u > 0.0 else 0) + 1) * 0.25)
        elif u < 200000.0:
            edges.append(2000.0 + (int((u - 2000.0) * 0.04) + 1) * 25.0)
        else:
            edges.append(math.inf)
    edges.sort()
    top = max(0.0, max(us))
    out = {"n": len(us), "mean": sum(us) / len(us)}
    for name, p in (("p50", 50), ("p90", 90), ("p99", 99), ("p99_9", 99.9)):
        out[name] = min(edges[max(1, math.ceil(p / 100.0 * len(us))) - 1], top)
    out["max"] = top
    return out


def test_the_summary_is_the_histograms_definition_across_blocks():
    rng = np.random.default_rng(7)
    timing = SyncTiming()
    rows = []
    t = 1000.0
    for k in range(3 * SyncTiming.BLOCK + 17):  # several full blocks and a part of one
        fed = t + rng.uniform(2e-6, 3e-5)
        done = fed + (3e-3 if k == 40 else 0.35 if k == 300 else rng.uniform(1e-6, 2e-5))
        plant = rng.uniform(0.0, 1e-5)
        timing.note(t, fed, done, plant)
        rows.append((t, fed, done, plant))
        t += 1e-4 + (7.3e-3 if k == 500 else 0.0)
    rows_a = np.array(rows)
    a, f, d, p = rows_a.T
    expected = {
        "sync_interval": np.diff(a), "feedback": f - a, "processing": d - a, "bookkeeping": d - f,
        "plant": p, "own": d - a - p,
    }
    summary = timing.summary()
    for name, seconds in expected.items():
        want = reference_summary([float(s) * 1e6 for s in seconds])
        got = summary[name]
        assert got["n"] == want["n"], name
        for key in ("mean", "p50", "p90", "p99", "p99_9", "max"):
            assert math.isclose(got[key], want[key], rel_tol=1e-9, abs_tol=1e-9), (name, key, got[key], want[key])
    assert summary["sync_interval"]["n"] == len(rows) - 1
    assert math.isclose(summary["sync_interval"]["max"], 7.4e3, rel_tol=1e-6)  # the gap, across a block's edge
    assert summary["processing"]["max"] > 3.5e5  # the overflow bin's duration is kept as the maximum


def test_a_summary_midway_and_one_histogram_alone():
    timing = SyncTiming()
    assert timing.summary()["feedback"]["n"] == 0
    timing.note(0.0, 5e-6, 2e-5, 8e-6)
    timing.note(1e-4, 1e-4 + 6e-6, 1e-4 + 2e-5, 8e-6)
    first = timing.summary()
    assert first["feedback"]["n"] == 2 and first["sync_interval"]["n"] == 1
    timing.note(2e-4, 2e-4 + 7e-6, 2e-4 + 2e-5, 8e-6)
    assert timing.summary()["sync_interval"]["n"] == 2  # a summary does not lose the interval after it
    h = LatencyHistogram()
    for s in (-1e-6, 0.0, 1e-6, 2.5e-3, 0.5):
        h.add(s)
    assert h.count == 5 and h.overflow == 1 and h.max_us == 0.5e6
    assert h.summary()["p50"] == reference_summary([-1.0, 0.0, 1.0, 2500.0, 500000.0])["p50"]
