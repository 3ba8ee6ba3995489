"""The in-process hardware: the emulator's plant called directly, with the bus's quantization
(encoder counts, counts/s, micro N m) and the bus's one-period delay, but no bus."""

from __future__ import annotations

import numpy as np

from rt_controller.hardware.base import HardwareInterface, JointScaling


class InProcessHardware(HardwareInterface):
    """Drives that are always operation-enabled, talking to ``plant`` without CAN."""

    def __init__(self, plant, scaling: JointScaling):
        self.plant = plant
        self.scaling = scaling
        self.pending_unm = np.zeros(4, dtype=np.int64)
        self.enabled = np.ones(4, dtype=np.bool_)
        self.q = np.zeros(4)
        self.q_dot = np.zeros(4)
        self._feedback = plant.feedback

    def deactivate(self) -> None:
        self.pending_unm[:] = 0
        self.enabled[:] = False

    def trigger(self) -> None:
        self._feedback = self.plant.sync(self.pending_unm, self.enabled)

    def read(self):
        fb = self._feedback
        self.scaling.to_joint(fb.position_counts, fb.velocity_counts_per_s, self.q, self.q_dot)
        return self.q, self.q_dot

    def write(self, torque_nm) -> None:
        self.scaling.to_wire(torque_nm, self.pending_unm)
