"""How the plant's time moves: one cycle period per SYNC (lock-step) or with the wall clock.

Both clocks answer the same calls at a SYNC, so the SYNC path does not ask which one it has:
``sample_at(now)`` (integrate up to this SYNC and latch the encoders, the first half of a SYNC;
``sample_now()`` instead where the clock needs no time for it),
``sync(cmd, enabled, now)`` (a plant with ``sync`` only: the whole step), ``after_apply()``
(once the SYNC's commands are applied) and ``prepare`` (None, or what integrates the coming
period ahead). They also say what time fault injections are scheduled in (``fault_time``).

* :class:`LockstepClock`: plant time moves only on SYNC, one cycle period per SYNC, so a run
  is deterministic and independent of the machine's speed. A plant with ``prepare`` integrates
  the coming period while the controller computes, so the next SYNC only latches the encoders
  (bit-identical: see ``Plant.prepare``).
* :class:`RealTimeClock`: plant time follows the wall clock. A SYNC integrates the wall time
  since the previous plant call; between SYNCs the emulator asks :meth:`RealTimeClock.advance_due`
  when to integrate on its own (:meth:`RealTimeClock.advance`), so the robot keeps moving, and
  coasting, whatever the controller does (docs/bus-protocol.md, section 3).
"""

from __future__ import annotations

import math

#: Real time: the loop integrates the plant itself after this many nominal periods without SYNC.
ADVANCE_AFTER_PERIODS = 1.5
#: Real time with a sub-stepped plant: no integration between SYNCs from this fraction of a
#: period before the expected SYNC until it came (one sub-step takes a few microseconds).
QUIET_BEFORE_SYNC = 0.05
#: ... and the sub-step boundaries lie this fraction of a period (at most half a sub-step)
#: before the SYNCs, so the step up to a SYNC is integrated before the SYNC arrives.
STEP_LEAD = 0.25
#: The shortest integration a SYNC asks for: a plant may not take a step of zero.
_MIN_ELAPSED_S = 1e-12


class LockstepClock:
    """Plant time per SYNC; the wall clock only times the drives' watchdogs and heartbeats."""

    lockstep = True
    #: Real time only: plant time runs (from the first SYNC on). Never in lock-step.
    started = False
    first_sync = 0.0

    def __init__(self, plant):
        self.plant = plant
        self.t0 = 0.0
        self.powered = False  # start() was called
        #: A plant that can integrate the coming period ahead (called after a SYNC's frames).
        self.prepare = getattr(plant, "prepare", None)
        #: ``sample_at`` without the time it does not need: the plant's own ``sample`` (one call
        #: less on the path of every SYNC's feedback).
        self.sample_now = getattr(plant, "sample", None)

    def start(self, now: float) -> None:
        self.t0 = now
        self.powered = True

    def sample_at(self, now: float):
        return self.plant.sample()

    def sync(self, cmd, enabled, now: float):
        return self.plant.sync(cmd, enabled)

    def after_apply(self) -> None:
        pass

    def fault_time(self, now: float) -> float:
        """Injections are scheduled in plant time: a run is reproducible."""
        return float(getattr(self.plant, "time_s", 0.0))


class RealTimeClock:
    """Plant time follows the wall clock ``now`` the emulator passes in.

    :param cycle_period_s: the nominal SYNC period.
    :param advance_step_s: the plant's fixed sub-step (it integrates wall time in steps of this
        length and carries the rest, like the robot plant); the clock then integrates each
        sub-step between SYNCs as its end passes (see :meth:`advance_due`). 0: only when a
        SYNC is late.
    """

    lockstep = False
    prepare = None
    sample_now = None  # a sample needs the time: sample_at(now)

    def __init__(self, plant, cycle_period_s: float, advance_step_s: float = 0.0):
        if not callable(getattr(plant, "advance", None)):
            raise ValueError(
                f"real-time mode needs a plant with advance(elapsed_s) and sync(..., elapsed_s); "
                f"{type(plant).__name__} has no advance(): run it in lock-step mode")
        self.plant = plant
        self.t0 = 0.0
        self.powered = False
        self.started = False  # the first SYNC started plant time
        self.first_sync = 0.0
        self.last = 0.0  # wall time up to which the plant is integrated
        self.last_sync: float | None = None  # arrival of the last SYNC
        self.cycle_period_s = cycle_period_s
        self._advance_after_s = ADVANCE_AFTER_PERIODS * cycle_period_s
        self._step_s = float(advance_step_s)
        self._step_lead_s = min(STEP_LEAD * cycle_period_s, 0.5 * self._step_s)
        self._guard_s = QUIET_BEFORE_SYNC * cycle_period_s
        self._grid_origin = 0.0  # wall time of the plant's sub-step boundary 0
        self._lead_pending = False

    def start(self, now: float) -> None:
        self.t0 = now
        self.powered = True

    def _elapsed(self, now: float) -> float:
        """The wall time the plant integrates at this SYNC (the first starts plant time)."""
        self.last_sync = now
        if self.started:
            elapsed = now - self.last
        else:
            elapsed = 0.0  # plant time starts here: the first SYNC only applies and samples
            self.started = True
            self.first_sync = now
            self._grid_origin = now - self._step_lead_s
            self._lead_pending = self._step_lead_s > 0.0
        self.last = now
        return elapsed if elapsed > 0.0 else _MIN_ELAPSED_S

    def sample_at(self, now: float):
        return self.plant.sample(self._elapsed(now))

    def sync(self, cmd, enabled, now: float):
        fb = self.plant.sync(cmd, enabled, self._elapsed(now))
        self.after_apply()
        return fb

    def after_apply(self) -> None:
        """After the first SYNC: carry ``STEP_LEAD`` into the plant's sub-step remainder, so its
        boundaries lie that long before the SYNCs (no integration: less than a sub-step)."""
        if self._lead_pending:
            self._lead_pending = False
            self.plant.advance(self._step_lead_s)

    def fault_time(self, now: float) -> float:
        """Injections are scheduled in wall time since the emulator started."""
        return now - self.t0

    def advance_due(self) -> float:
        """When to integrate between SYNCs next.

        Without a sub-step: when no SYNC came for 1.5 periods (then every 1.5 periods), so the
        robot moves, and coasts, whatever the master does. With one (a plant that integrates in
        fixed sub-steps and carries the rest): at each sub-step boundary, as it passes, except
        in the quiet time just before the expected SYNC (until the SYNC is late by half a
        period); the boundaries lie ``STEP_LEAD`` of a period before the SYNCs (the first SYNC
        sets the phase), so a SYNC on schedule finds the plant integrated up to it and only
        latches the encoders, and one off schedule integrates at most about a sub-step.
        """
        last = self.last
        h = self._step_s
        if not h:
            return last + self._advance_after_s
        origin = self._grid_origin
        boundary = origin + (math.floor((last - origin) / h + 1e-6) + 1) * h + 1e-8
        last_sync = self.last_sync if self.last_sync is not None else last
        resume = last_sync + self._advance_after_s
        if last_sync + self.cycle_period_s - self._guard_s <= boundary < resume:
            return resume
        return boundary

    def advance(self, now: float) -> None:
        """No SYNC for a while: integrate up to ``now`` under the active command."""
        self.plant.advance(now - self.last)
        self.last = now

    def integrate_to(self, now: float, cmd, enabled) -> None:
        """Integrate to ``now`` with the command applied so far, then apply ``cmd`` (a drive
        switched its torque off between SYNCs). The samples this takes are not sent: the next
        SYNC's velocity covers the time since."""
        self.plant.sync(cmd, enabled, max(now - self.last, _MIN_ELAPSED_S))
        self.last = now
