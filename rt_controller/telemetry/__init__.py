"""Telemetry of the control loop: the per-cycle record and its publication over Zenoh.

- :mod:`~rt_controller.telemetry.record`: the record dtype (one row per control cycle).
- :mod:`~rt_controller.telemetry.publisher`: what the loop writes to (``TelemetryPublisher``,
  ``ArraySink``, ``NullSink``; all :class:`TelemetrySink`).
- :mod:`~rt_controller.telemetry.config`: the ``[telemetry]`` TOML table, Zenoh session config.
- :mod:`~rt_controller.telemetry.wire`: key expressions, run header, schema hash, the version 1
  batch header.
- :mod:`~rt_controller.telemetry.arrow_wire`: the batches as Arrow IPC streams (version 2; the
  publisher process and readers only: it imports pyarrow).
- :mod:`~rt_controller.telemetry.ring`: the shared-memory ring between loop and publisher process.
- :mod:`~rt_controller.telemetry.metrics`: RMSE criteria of the paper (eq. 53, 54).

Format and design notes: docs/telemetry.md.
"""

from rt_controller.telemetry.config import TelemetryConfig
from rt_controller.telemetry.metrics import rmse_alpha_deg, rmse_xy_m
from rt_controller.telemetry.publisher import ArraySink, NullSink, TelemetryPublisher, TelemetrySink, TelemetryStats
from rt_controller.telemetry.record import CYCLE_DTYPE, CYCLE_FIELDS, empty_records

__all__ = [
    "CYCLE_DTYPE",
    "CYCLE_FIELDS",
    "empty_records",
    "TelemetryConfig",
    "TelemetryPublisher",
    "TelemetrySink",
    "TelemetryStats",
    "ArraySink",
    "NullSink",
    "rmse_xy_m",
    "rmse_alpha_deg",
]
