"""Emulated CiA 402 servo drives: one :class:`DriveNode` per joint (node ids 1..4)."""

from plant_emulator.drive.node import DriveNode
from plant_emulator.drive.report import FaultRecord, NodeReport, TrafficCounters

__all__ = ["DriveNode", "NodeReport", "TrafficCounters", "FaultRecord"]
