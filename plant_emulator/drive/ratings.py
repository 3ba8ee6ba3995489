"""The drive's ratings in its object dictionary, taken from the plant's description.

The plant clamps the torque to the peak torque, folds it back to the continuous torque when
the I^2 t budget is spent, counts the encoder and the drive faults above the speed limit. The
same figures are objects of the drive (CiA 402 0x6072, 0x6076, 0x6080, 0x608F; manufacturer
0x2110, 0x2100:04), which a master reads over SDO. Deriving both from one description keeps
them from disagreeing: :func:`rated_dictionary` returns the node's object dictionary with the
defaults (and the target-torque limits of 0x6071) replaced by the description's values, so an
NMT reset restores the rated values, not the EDS's.

Any object with the attributes of :class:`DriveRatings` is a description here: the robot's
:class:`dualv.description.RobotDescription` (``plant.desc``) or the bench plant's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from drivers.cia402.objects import (
    CONTINUOUS_TORQUE_MNM, ENCODER_INCREMENTS, I2T_TIME_MS, MAX_MOTOR_SPEED_RPM, MAX_TORQUE_PERMILLE,
    MOTOR_REVOLUTIONS, OVERSPEED_RPM, PEAK_TORQUE_MNM, RATED_TORQUE_MNM, TARGET_TORQUE_PERMILLE,
)
from drivers.cia402.od import DriveDictionary, ObjectEntry


@dataclass(frozen=True)
class DriveRatings:
    """What the drive's objects say about its power stage and encoder (SI units, rpm)."""

    peak_torque: float  # [N m] clamp of the torque pipeline
    continuous_torque: float  # [N m] rated torque 0x6076, I^2 t fold-back level
    i2t_time: float  # [s] time at peak torque from cold before folding back
    max_speed_rpm: float  # [rpm] the drive faults above it
    counts_per_rev: int  # encoder increments per revolution

    @classmethod
    def of(cls, description) -> "DriveRatings":
        """The ratings of any object with these attributes (e.g. ``plant.desc``)."""
        return cls(float(description.peak_torque), float(description.continuous_torque),
                   float(description.i2t_time), float(description.max_speed_rpm),
                   int(description.counts_per_rev))

    def object_values(self) -> dict[tuple[int, int], int]:
        """(index, sub-index) -> value of every object these ratings determine."""
        if not (self.peak_torque > 0 and self.continuous_torque > 0 and self.i2t_time > 0
                and self.max_speed_rpm > 0 and self.counts_per_rev > 0):
            raise ValueError(f"drive ratings must all be positive, got {self}")
        rated_mnm = round(self.continuous_torque * 1e3)
        return {
            PEAK_TORQUE_MNM: round(self.peak_torque * 1e3),
            CONTINUOUS_TORQUE_MNM: rated_mnm,
            I2T_TIME_MS: round(self.i2t_time * 1e3),
            RATED_TORQUE_MNM: rated_mnm,
            # per mille of the rated torque: 127 N m / 22 N m -> 5773
            MAX_TORQUE_PERMILLE: round(self.peak_torque / self.continuous_torque * 1e3),
            MAX_MOTOR_SPEED_RPM: round(self.max_speed_rpm),
            OVERSPEED_RPM: round(self.max_speed_rpm),
            ENCODER_INCREMENTS: int(self.counts_per_rev),
            MOTOR_REVOLUTIONS: 1,
        }


def ratings_of_plant(plant) -> DriveRatings | None:
    """The ratings of ``plant.desc``, or None for a plant without a description (test doubles)."""
    desc = getattr(plant, "desc", None)
    if desc is None:
        return None
    try:
        return DriveRatings.of(desc)
    except AttributeError:
        return None


def rated_dictionary(od: DriveDictionary, ratings: DriveRatings | None) -> DriveDictionary:
    """``od`` with the defaults of the rated objects (and 0x6071's range) from ``ratings``.

    Objects the dictionary lacks are skipped (another drive's EDS); a value that does not fit
    an object's type or EDS range is an error a user must fix in the description.
    """
    if ratings is None:
        return od
    values = ratings.object_values()
    entries: dict[tuple[int, int], ObjectEntry] = {(e.index, e.subindex): e for e in od}
    for key, value in values.items():
        entry = entries.get(key)
        if entry is None:
            continue
        lo, hi = entry.natural_range() or (None, None)
        if lo is not None and not lo <= value <= hi:
            raise ValueError(f"0x{key[0]:04X}:{key[1]:02X} ({entry.name}) cannot hold {value} "
                             f"({entry.type_name}); check the drive ratings of the description")
        entries[key] = dataclasses.replace(entry, default=value)
    limit = values[MAX_TORQUE_PERMILLE]
    entry = entries.get(TARGET_TORQUE_PERMILLE)
    if entry is not None:
        lo, hi = entry.natural_range()
        if limit > hi:
            raise ValueError(f"peak torque {ratings.peak_torque} N m is {limit} per mille of the "
                             f"continuous torque: more than 0x6071 ({entry.type_name}) can carry")
        # CiA 402: the target torque is limited by the max torque 0x6072.
        entries[TARGET_TORQUE_PERMILLE] = dataclasses.replace(entry, low=-limit, high=limit)
    return DriveDictionary(entries, od.node_id, od.source, dict(od.device_info))
