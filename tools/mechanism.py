"""The robot itself in Rerun: the four legs and the platform as 2D line strips.

Per recorded cycle (no decimation, so the picture at the time cursor is the cycle the error
plots show there), four entities:

- ``mechanism/measured/legs``: four strips A_i -> B_i -> P_i (base joint, elbow, platform
  end) from the measured joints ``q`` and the measured pose (forward kinematics of ``q``);
- ``mechanism/measured/platform``: the bar between the platform's two ends at ``pose``;
- ``mechanism/desired/legs``, ``mechanism/desired/platform``: the same from ``q_d`` and
  ``pose_d``, drawn as a translucent grey ghost.

Coordinates are mm in the robot's base frame with y negated: Rerun's 2D views have y
pointing down, the robot's y points up, so the view shows the robot the right way up. The
geometry (crank, coupler, platform, base joints) comes from the run header's ``geometry``
(the flat array of :mod:`dualv.kinematics`), else from the default robot description when the
run used it; without either no mechanism is drawn (the plots are unaffected).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np

from dualv import kinematics as kin

from tools.rerun_schema import MECHANISM_ENTITIES

LEGS, PLATFORM, LEGS_DESIRED, PLATFORM_DESIRED = MECHANISM_ENTITIES

_LEG_COLORS = ((31, 119, 180, 255), (255, 127, 14, 255), (44, 160, 44, 255), (214, 39, 40, 255))
_PLATFORM_COLOR = (40, 40, 40, 255)
_GHOST_COLOR = (128, 128, 128, 110)


def geometry_from_meta(meta: Mapping | None) -> np.ndarray | None:
    """The flat geometry array of the recorded robot, or None when the run header does not
    say and the run did not use the default description."""
    meta = meta or {}
    g = meta.get("geometry")
    if g is not None:
        try:
            arr = np.asarray(g, dtype=np.float64)
        except (TypeError, ValueError):
            return None
        return arr if arr.shape == (kin.GEO_SIZE,) and np.all(np.isfinite(arr)) else None
    name, geo = _default_geometry()
    return geo.copy() if meta.get("description") in (None, name) else None


@functools.lru_cache(maxsize=1)
def _default_geometry() -> tuple[str, np.ndarray]:
    from dualv.description import load_description

    default = load_description()
    return default.name, default.geometry()


def points(geo: np.ndarray, q: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(legs, platform) in drawing coordinates (mm, y negated): legs ``(n, 4, 3, 2)`` as
    A_i, B_i, P_i per leg; platform ``(n, 2, 2)``, its two ends."""
    l1, hp = geo[kin.GEO_L1], geo[kin.GEO_HALF_PLATFORM]
    base = geo[kin.GEO_BASE : kin.GEO_BASE + 2 * kin.N_LEGS].reshape(kin.N_LEGS, 2)
    ends = geo[kin.GEO_END : kin.GEO_END + kin.N_LEGS]
    n = len(q)
    half = hp * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], axis=-1)  # (n, 2)
    legs = np.empty((n, kin.N_LEGS, 3, 2))
    legs[:, :, 0] = base[None]
    legs[:, :, 1, 0] = base[None, :, 0] + l1 * np.cos(q)
    legs[:, :, 1, 1] = base[None, :, 1] + l1 * np.sin(q)
    legs[:, :, 2] = pose[:, None, :2] + ends[None, :, None] * half[:, None, :]
    platform = np.stack([pose[:, :2] - half, pose[:, :2] + half], axis=1)
    scale = np.array([1e3, -1e3])
    return legs * scale, platform * scale


def view_bounds(geo: np.ndarray) -> tuple[list[float], list[float]]:
    """(x range, y range) in drawing coordinates that hold the whole robot: the base joints
    and a crank's length around them, in mm."""
    base = geo[kin.GEO_BASE : kin.GEO_BASE + 2 * kin.N_LEGS].reshape(kin.N_LEGS, 2) * np.array([1e3, -1e3])
    reach = 1e3 * geo[kin.GEO_L1] * 1.1
    lo, hi = base.min(axis=0) - reach, base.max(axis=0) + reach
    return [float(lo[0]), float(hi[0])], [float(lo[1]), float(hi[1])]


class _StripsBatch:
    """Strips (list<fixed_size_list<float32, 2>>) posing as the ``LineStrips2D:strips`` batch,
    built from numpy buffers instead of one Python array per strip."""

    __slots__ = ("_array", "_descriptor")

    def __init__(self, pts: np.ndarray, descriptor):
        import pyarrow as pa  # deferred: rerun brings it, the geometry above needs neither

        n_strips, n_points = pts.shape[0], pts.shape[1]
        flat = pa.array(np.ascontiguousarray(pts, dtype=np.float32).reshape(-1), type=pa.float32())
        xy = pa.FixedSizeListArray.from_arrays(flat, type=pa.list_(pa.field("item", pa.float32(), nullable=False), 2))
        offsets = pa.array(np.arange(0, (n_strips + 1) * n_points, n_points, dtype=np.int32))
        self._array = pa.ListArray.from_arrays(offsets, xy, type=pa.list_(pa.field("item", xy.type, nullable=False)))
        self._descriptor = descriptor

    def as_arrow_array(self):
        return self._array

    def component_descriptor(self):
        return self._descriptor


def log_styles(rec) -> None:
    """The static colours and widths of the mechanism's entities."""
    import rerun as rr

    # The ghost is drawn under the measured robot (lower draw order), the platform over the legs.
    for path, colors, radius, order in ((LEGS, list(_LEG_COLORS), 2.5, 20.0), (PLATFORM, [_PLATFORM_COLOR], 5.0, 21.0),
                                        (LEGS_DESIRED, [_GHOST_COLOR], 2.5, 10.0),
                                        (PLATFORM_DESIRED, [_GHOST_COLOR], 5.0, 11.0)):
        rr.log(path, rr.LineStrips2D.from_fields(colors=colors, radii=[radius], draw_order=order), static=True,
               recording=rec)


def send(rec, geo: np.ndarray, rows: np.ndarray, indexes) -> None:
    """One row per cycle of ``rows`` on each of the mechanism's entities."""
    import rerun as rr

    descriptor = rr.LineStrips2D.descriptor_strips()
    n = len(rows)
    for legs_path, platform_path, qf, pf in ((LEGS, PLATFORM, "q", "pose"), (LEGS_DESIRED, PLATFORM_DESIRED, "q_d", "pose_d")):
        legs, platform = points(geo, np.asarray(rows[qf], dtype=np.float64), np.asarray(rows[pf], dtype=np.float64))
        for path, pts, per_row in ((legs_path, legs.reshape(n * kin.N_LEGS, 3, 2), kin.N_LEGS), (platform_path, platform, 1)):
            col = rr.ComponentColumn(descriptor, _StripsBatch(pts, descriptor),
                                     offsets=np.arange(0, (n + 1) * per_row, per_row, dtype=np.int32))
            rr.send_columns(path, indexes=indexes, columns=[col], recording=rec)
