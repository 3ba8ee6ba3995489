"""Loss accounting of a telemetry stream, from the batch and cycle sequence numbers.

A gap in the batch sequence numbers is a batch lost between publisher and subscriber; a gap
in the cycle numbers is a cycle that never arrived (a lost batch, or rows dropped at the
controller's ring, which the batch header reports separately), unless it lies inside
contiguous batches: then the controller skipped those cycles after an overrun and never
published them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from rt_controller.telemetry.wire import BatchHeader


@dataclass
class LossAccounting:
    """Counts what arrived and what is missing, from batch and cycle sequence numbers."""

    batches: int = 0
    rows: int = 0
    first_batch_seq: int | None = None
    last_batch_seq: int | None = None
    first_cycle: int | None = None
    last_cycle: int | None = None
    batch_gaps: int = 0  # gap events in the batch sequence
    batches_missing: int = 0  # batches never received (incl. trailing ones known from the end header)
    cycle_gaps: int = 0  # gap events in the cycle sequence that are telemetry loss
    cycles_missing: int = 0  # cycles published but never received
    cycles_skipped: int = 0  # cycles the controller did not run (overrun policy "skip"): no row, no loss
    out_of_order: int = 0  # batches older than one already received (ignored)
    ring_dropped: int = 0  # rows the controller's ring dropped (from each batch's header or metadata)
    malformed: int = 0  # samples that were not valid batches
    other_run: int = 0  # batches of another run id (ignored)
    expected_last_batch_seq: int | None = None  # from the final run header

    def observe(self, header: BatchHeader, cycles: np.ndarray) -> bool:
        """Account for one batch; ``False`` if it must be ignored (duplicate/out of order)."""
        seq = header.batch_seq
        if self.last_batch_seq is not None and seq <= self.last_batch_seq:
            self.out_of_order += 1
            return False
        contiguous = True
        if self.last_batch_seq is None:
            self.first_batch_seq = seq
        elif seq > self.last_batch_seq + 1:
            contiguous = False
            self.batch_gaps += 1
            self.batches_missing += seq - self.last_batch_seq - 1
        self.last_batch_seq = seq
        self.batches += 1
        self.rows += len(cycles)
        dropped_here = max(0, header.ring_dropped - self.ring_dropped)  # rows the ring lost since the last batch
        self.ring_dropped = max(self.ring_dropped, header.ring_dropped)
        if len(cycles):
            # A gap in the cycle numbers is loss only where rows were published and not
            # received (a gap across missing batches, rows the ring dropped); inside
            # contiguous batches it is cycles the controller skipped after an overrun.
            steps = np.diff(cycles)
            inner = steps[steps > 1] - 1
            prev = self.last_cycle
            boundary = int(cycles[0] - prev - 1) if prev is not None and cycles[0] > prev + 1 else 0
            lost = boundary if not contiguous else 0
            skippable = (0 if not contiguous else boundary) + int(inner.sum())
            from_drops = min(dropped_here, skippable)
            lost += from_drops
            if lost:
                self.cycle_gaps += 1
                self.cycles_missing += lost
            self.cycles_skipped += skippable - from_drops
            if self.first_cycle is None:
                self.first_cycle = int(cycles[0])
            self.last_cycle = int(cycles[-1])
        return True

    def finish(self) -> None:
        """Count trailing batches the end-of-run header says were sent but never arrived."""
        exp = self.expected_last_batch_seq
        if exp is not None and (self.last_batch_seq is None or exp > self.last_batch_seq):
            last = -1 if self.last_batch_seq is None else self.last_batch_seq
            self.batch_gaps += 1
            self.batches_missing += exp - last
            self.expected_last_batch_seq = exp

    @property
    def lost(self) -> bool:
        return bool(self.batches_missing or self.cycles_missing or self.ring_dropped)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["lost"] = self.lost
        d["summary"] = self.summary()
        return d

    def summary(self) -> str:
        if not self.batches:
            return "no telemetry received"
        parts = [f"{self.rows} cycles ({self.first_cycle}..{self.last_cycle}) in {self.batches} batches"]
        if self.lost:
            parts.append(
                f"LOSS: {self.batches_missing} batches missing in {self.batch_gaps} gaps, "
                f"{self.cycles_missing} cycles missing in {self.cycle_gaps} gaps, "
                f"{self.ring_dropped} rows dropped at the controller's ring"
            )
        else:
            parts.append("nothing lost")
        if self.cycles_skipped:
            parts.append(f"{self.cycles_skipped} cycles skipped by the controller after overruns (not run, so not published)")
        if self.first_batch_seq:
            parts.append(f"joined late at batch {self.first_batch_seq}")
        if self.out_of_order or self.malformed or self.other_run:
            parts.append(f"ignored: {self.out_of_order} out of order, {self.malformed} malformed, "
                         f"{self.other_run} of another run")
        return "; ".join(parts)
