"""How a run's telemetry is laid out in Rerun: entity paths, units, series names, blueprint.

One place decides where every record field goes, so the bridge (live), ``write_rrd``
(offline) and ``read_rrd`` (back to records) agree. docs/telemetry.md has the same table for
people.

Two kinds of entities, all ``Scalars`` time series on the timelines ``time`` (duration,
seconds since the start of the trajectory, 1 ns resolution) and ``cycle`` (sequence, the
control cycle number k):

- *record* entities hold the record fields unchanged, in SI units, one row per control
  cycle. ``read_rrd`` rebuilds the records array from these alone.
- *derived* entities are what the paper plots: Cartesian errors in mm and deg (one row per
  cycle) and the lumped parameter values from the run header as reference lines (two rows
  per written block: its first and last time, enough for a flat line).

``rerun`` is imported inside the two functions that build its objects: importing it is slow
and starts threads, and the layout itself is needed without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TIMELINE_TIME = "time"
TIMELINE_CYCLE = "cycle"

META_ENTITY = "meta/run"  # static TextDocument: the run header as JSON
SUMMARY_ENTITY = "meta/summary"  # static TextDocument: the run header for people (markdown)
BRIDGE_ENTITY = "meta/bridge"  # static TextDocument: the bridge's loss accounting as JSON

_JOINT_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40))
_REFERENCE_COLOR = (128, 128, 128)


@dataclass(frozen=True)
class RecordEntity:
    """A record field (or some of its elements) stored losslessly at ``path``."""

    path: str
    field: str
    index: tuple[int, ...] | None  # elements of the field, None = all
    names: tuple[str, ...]
    unit: str
    doc: str


def _joint_names(prefix: str) -> tuple[str, ...]:
    return tuple(f"{prefix}{i}" for i in range(1, 5))


RECORD_ENTITIES: tuple[RecordEntity, ...] = (
    RecordEntity("joints/q", "q", None, _joint_names("q"), "rad", "measured joint positions"),
    RecordEntity("joints/q_dot", "q_dot", None, _joint_names("q_dot"), "rad/s", "measured joint velocities"),
    RecordEntity("joints/q_d", "q_d", None, _joint_names("q_d"), "rad", "desired joint positions (eq. 45)"),
    RecordEntity("joints/e", "e", None, _joint_names("e"), "rad", "joint error e = q_d - q (eq. 5)"),
    RecordEntity("joints/r", "r", None, _joint_names("r"), "rad/s", "combined error r (eq. 6)"),
    RecordEntity("torque/projected", "torque", None, _joint_names("Gamma*_"), "N m",
                 "torque command after projection Gamma* = R Gamma_input (eq. 38/51)"),
    RecordEntity("torque/input", "torque_input", None, _joint_names("Gamma_"), "N m",
                 "control input before projection (eq. 38)"),
    RecordEntity("params/m_tp/estimate", "theta_hat", (0,), ("m_tp estimate",), "kg",
                 "estimated lumped platform mass m_tp (eq. 52)"),
    RecordEntity("params/I_tp/estimate", "theta_hat", (1,), ("I_tp estimate",), "kg m^2",
                 "estimated lumped platform inertia I_tp (eq. 52)"),
    # The pose split by unit, so that a plot never puts metres and radians on one axis.
    RecordEntity("pose/xy/measured", "pose", (0, 1), ("x", "y"), "m",
                 "platform position, forward kinematics of measured q"),
    RecordEntity("pose/xy/desired", "pose_d", (0, 1), ("x_d", "y_d"), "m", "desired platform position (eq. 41)"),
    RecordEntity("pose/alpha/measured", "pose", (2,), ("alpha",), "rad",
                 "platform orientation, forward kinematics of measured q"),
    RecordEntity("pose/alpha/desired", "pose_d", (2,), ("alpha_d",), "rad", "desired platform orientation (eq. 41)"),
    RecordEntity("gains/kp", "kp", None, _joint_names("kp"), "N m/rad", "proportional gains in effect (eq. 13a)"),
    RecordEntity("gains/kv", "kv", None, _joint_names("kv"), "N m s/rad", "derivative gains in effect (eq. 13b)"),
    RecordEntity("timing/period", "period_us", None, ("period",), "us", "time since the previous cycle started"),
    RecordEntity("timing/compute", "compute_us", None, ("compute",), "us", "time in the control law"),
    RecordEntity("timing/latency", "latency_us", None, ("latency",), "us", "SYNC sent -> command sent"),
)

#: Where earlier recordings kept a field, read when the field's current entities are absent.
LEGACY_ENTITIES: tuple[RecordEntity, ...] = (
    RecordEntity("pose/measured", "pose", None, ("x", "y", "alpha"), "m, m, rad", "platform pose (before the split by unit)"),
    RecordEntity("pose/desired", "pose_d", None, ("x_d", "y_d", "alpha_d"), "m, m, rad", "desired pose (before the split by unit)"),
)

#: Fields carried by the timelines rather than by an entity.
TIMELINE_FIELDS = ("cycle", "time")

ERROR_XY_ENTITY = "cartesian_error/xy"  # [e_x, e_y] in mm, e = pose - pose_d
ERROR_ALPHA_ENTITY = "cartesian_error/alpha"  # [e_alpha] in deg
LUMPED_ENTITIES = ("params/m_tp/lumped", "params/I_tp/lumped")  # reference lines from meta

DERIVED_ENTITIES: tuple[tuple[str, tuple[str, ...], str, str], ...] = (
    (ERROR_XY_ENTITY, ("e_x", "e_y"), "mm", "Cartesian position error pose - pose_d (x, y)"),
    (ERROR_ALPHA_ENTITY, ("e_alpha",), "deg", "orientation error alpha - alpha_d"),
    (LUMPED_ENTITIES[0], ("m_tp lumped",), "kg", "lumped m_tp from the run header (reference)"),
    (LUMPED_ENTITIES[1], ("I_tp lumped",), "kg m^2", "lumped I_tp from the run header (reference)"),
)

#: The robot drawn as line strips (tools.mechanism), one row per cycle when the geometry is known.
MECHANISM_ENTITIES = ("mechanism/measured/legs", "mechanism/measured/platform",
                      "mechanism/desired/legs", "mechanism/desired/platform")

#: Entities with exactly one row per control cycle.
PER_CYCLE_ENTITIES: tuple[str, ...] = (tuple(e.path for e in RECORD_ENTITIES) + (ERROR_XY_ENTITY, ERROR_ALPHA_ENTITY)
                                       + MECHANISM_ENTITIES)


def extra_entity(field: str) -> RecordEntity:
    """Where a record field this module does not know about goes (``extra/<field>``)."""
    return RecordEntity(f"extra/{field}", field, None, (field,), "", "record field without a dedicated entity")


def record_entities(dtype: np.dtype) -> list[RecordEntity]:
    """The record entities for a row dtype: the known ones present in it, plus one
    ``extra/<field>`` entity per unknown numeric field."""
    names = set(dtype.names)
    out = [e for e in RECORD_ENTITIES if e.field in names]
    known = {e.field for e in RECORD_ENTITIES} | set(TIMELINE_FIELDS)
    for name in dtype.names:
        sub = dtype.fields[name][0]
        if name not in known and np.issubdtype(sub.base, np.number):
            n = int(np.prod(sub.shape)) if sub.shape else 1
            e = extra_entity(name)
            out.append(RecordEntity(e.path, name, None, tuple(f"{name}[{i}]" for i in range(n)) if n > 1 else (name,), "", e.doc))
    return out


def series_style(path: str, names: tuple[str, ...]):
    """The static ``SeriesLines`` (legend names, colours) of an entity."""
    import rerun as rr  # deferred: see the module docstring

    if path in LUMPED_ENTITIES:
        return rr.SeriesLines(names=list(names), colors=[_REFERENCE_COLOR], widths=[1.5])
    colors = list(_JOINT_COLORS[: len(names)]) if len(names) > 1 else [_JOINT_COLORS[0]]
    return rr.SeriesLines(names=list(names), colors=colors)


def blueprint(*, show_torque_input: bool = True, mechanism_bounds: tuple[list[float], list[float]] | None = None):
    """Views laid out like the paper's figures (Figs. 6-9) plus gains, timing and joints.
    ``mechanism_bounds``: (x range, y range) of the robot view (mm), else fitted to the data."""
    import rerun.blueprint as rrb  # deferred: see the module docstring

    def ts(origin: str, name: str, contents: str = "$origin/**"):
        return rrb.TimeSeriesView(origin=origin, contents=contents, name=name,
                                  plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightTop))

    err_xy = lambda: ts(ERROR_XY_ENTITY, "Cartesian error e_x, e_y [mm] (Figs. 6, 7)")  # noqa: E731
    err_a = lambda: ts(ERROR_ALPHA_ENTITY, "Orientation error e_alpha [deg] (Figs. 6, 7)")  # noqa: E731
    m_tp = lambda: ts("params/m_tp", "m_tp [kg]: estimate and lumped value (Fig. 8)")  # noqa: E731
    i_tp = lambda: ts("params/I_tp", "I_tp [kg m^2]: estimate and lumped value (Fig. 8)")  # noqa: E731
    tq = lambda: ts("torque/projected", "Torques after projection Gamma* [N m] (Fig. 9)")  # noqa: E731
    timing = lambda: ts("timing", "Loop timing: period, compute, latency [us]")  # noqa: E731
    # The robot at the time cursor: measured legs and platform, the desired ones as a ghost.
    bounds = None if mechanism_bounds is None else rrb.VisualBounds2D(x_range=mechanism_bounds[0], y_range=mechanism_bounds[1])
    robot = lambda: rrb.Spatial2DView(origin="mechanism", name="Robot [mm]: measured, desired as ghost",  # noqa: E731
                                      visual_bounds=bounds)
    torques = [tq()]
    if show_torque_input:
        torques.append(ts("torque/input", "Torques before projection Gamma_input [N m]"))
    return rrb.Blueprint(
        rrb.Tabs(
            rrb.Grid(robot(), err_xy(), err_a(), m_tp(), i_tp(), tq(), name="Overview"),
            rrb.Horizontal(robot(), rrb.Vertical(err_xy(), err_a()), column_shares=[1, 1], name="Robot"),
            rrb.Vertical(err_xy(), err_a(), name="Tracking errors"),
            rrb.Vertical(m_tp(), i_tp(), name="Parameters"),
            rrb.Vertical(*torques, name="Torques"),
            rrb.Vertical(ts("gains/kp", "Gains kp [N m/rad] (eq. 13a)"),
                         ts("gains/kv", "Gains kv [N m s/rad] (eq. 13b)"), name="Gains"),
            rrb.Vertical(timing(), name="Timing"),
            rrb.Grid(ts("joints/q", "q [rad]"), ts("joints/q_d", "q_d [rad]"), ts("joints/q_dot", "q_dot [rad/s]"),
                     ts("joints/e", "e = q_d - q [rad]"), ts("joints/r", "r [rad/s]"), name="Joints"),
            rrb.Grid(ts("pose/xy", "x, y and x_d, y_d [m]"),
                     ts("pose/alpha", "alpha and alpha_d [rad]"),
                     rrb.TextDocumentView(origin=SUMMARY_ENTITY, name="Run"),
                     name="Pose and run"),
        ),
        collapse_panels=False,
    )
