"""Telemetry of the control loop: the per-cycle record and its publication over Zenoh."""
