"""What every hardware interface shares: the joint <-> drive scaling, and the interface itself.

The conversions are :mod:`drivers.units` kernels, so the in-process simulation and a run over
the bus quantize the same way.
"""

from __future__ import annotations

import abc

import numpy as np

from drivers import units


class JointScaling:
    """Encoder resolution, zero offsets and directions of the four joints (robot description
    sections [encoder] and [joints])."""

    def __init__(self, counts_per_rev, offsets, directions):
        """``counts_per_rev``: one value for every joint, or one per joint."""
        self.counts_per_rev = np.broadcast_to(np.asarray(counts_per_rev, dtype=float), (4,)).copy()
        self.offsets = np.asarray(offsets, dtype=np.int64).copy()
        self.directions = np.asarray(directions, dtype=np.int64).copy()

    @classmethod
    def from_description(cls, desc) -> "JointScaling":
        return cls(desc.joint_counts_per_rev, desc.joint_offset_counts, desc.joint_direction)

    def to_joint(self, position_counts, velocity_counts, q_out, q_dot_out) -> None:
        units.feedback_to_joint(position_counts, velocity_counts, self.counts_per_rev, self.offsets, self.directions, q_out, q_dot_out)

    def to_wire(self, torque_nm, out_unm) -> None:
        units.joint_torque_to_wire(torque_nm, self.directions, out_unm)


class HardwareInterface(abc.ABC):
    """Life cycle and cyclic exchange of the four joints."""

    n_joints = 4

    def configure(self) -> None:  # noqa: B027 - optional stage
        """Find and configure the hardware (no motion)."""

    def activate(self) -> None:  # noqa: B027
        """Enable the actuators (torque possible from now on)."""

    def deactivate(self) -> None:  # noqa: B027
        """Command zero torque and disable the actuators."""

    @abc.abstractmethod
    def trigger(self) -> None:
        """Start a cycle (SYNC): the drives latch their encoders and apply the last command."""

    @abc.abstractmethod
    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(q [rad], q_dot [rad/s]) sampled at the last trigger. Arrays are reused."""

    @abc.abstractmethod
    def write(self, torque_nm: np.ndarray) -> None:
        """Send the joint torque command [N m]; it acts from the next trigger on."""

    def close(self) -> None:  # noqa: B027
        """Release resources."""
