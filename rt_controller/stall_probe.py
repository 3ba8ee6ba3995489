"""The machine's own stall floor, measured the way the control loop would suffer it.

A busy loop on the controller's CPU reads the clock as fast as it can; every gap longer than
``gap_us`` between two readings is time the process did not run (the hypervisor, other
processes, interrupts). From the same samples, a virtual 10 kHz loop with the real loop's
accounting (absolute deadlines, ``skip`` policy, ``work_us`` of work per cycle) counts the
deadlines it would have missed from the stalls alone. A real-time loop cannot do better than
this floor on this machine; its own misses are reported as a ratio to it.
"""

from __future__ import annotations

import os
import time

import numpy as np
from numba import njit


@njit(cache=True)
def _virtual_loop_misses(starts_ns, gaps_ns, duration_ns, period_ns, work_ns):
    """Deadline misses of a periodic loop with ``work_ns`` per cycle, stalled by the gaps
    (start time, length) that the probe saw. Returns (cycles due, missed, overruns)."""
    due = 0
    missed = 0
    overruns = 0
    g = 0
    n_gaps = starts_ns.shape[0]
    t = 0  # the loop's own notion of "now"
    while True:
        deadline = due * period_ns
        if deadline >= duration_ns:
            break
        if t < deadline:
            t = deadline  # spinning until the deadline
        # stalls that began before t push t forward
        while g < n_gaps and starts_ns[g] <= t:
            end = starts_ns[g] + gaps_ns[g]
            if end > t:
                t = end
            g += 1
        if t > deadline + period_ns:
            behind = (t - deadline) // period_ns
            due += behind
            missed += behind
            deadline = due * period_ns
            if deadline >= duration_ns:
                break
            if t < deadline:
                t = deadline
        # the cycle's work, stretched by every stall that begins during it
        end_work = t + work_ns
        while g < n_gaps and starts_ns[g] < end_work:
            end_work += gaps_ns[g]
            g += 1
        t = end_work
        due += 1
        if t > due * period_ns:
            overruns += 1
    return due, missed, overruns


def measure_floor(duration_s: float = 2.0, rate_hz: float = 10000.0, work_us: float = 30.0, gap_us: float = 10.0, cpu: int | None = None) -> dict:
    """Probe the stalls for ``duration_s`` (pinned to ``cpu`` if given)."""
    previous = None
    if cpu is not None:
        previous = os.sched_getaffinity(0)
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            previous = None
    try:
        clock = time.perf_counter_ns
        gap_ns = int(gap_us * 1e3)
        starts = []
        lengths = []
        t_start = clock()
        end = t_start + int(duration_s * 1e9)
        prev = t_start
        append_s, append_l = starts.append, lengths.append
        while prev < end:
            now = clock()
            d = now - prev
            if d > gap_ns:
                append_s(prev - t_start)
                append_l(d)
            prev = now
        total = prev - t_start
    finally:
        if previous is not None:
            os.sched_setaffinity(0, previous)
    s = np.array(starts, dtype=np.int64)
    g = np.array(lengths, dtype=np.int64)
    period = int(round(1e9 / rate_hz))
    due, missed, overruns = _virtual_loop_misses(s, g, total, period, int(work_us * 1e3))
    return {
        "duration_s": total / 1e9,
        "stall_pct": 100.0 * float(g.sum()) / total,
        "stalls_over_100us_per_s": float((g > 100_000).sum()) / (total / 1e9),
        "longest_stall_us": float(g.max() / 1e3) if g.size else 0.0,
        "deadline_miss_pct": 100.0 * (missed + overruns) / max(due, 1),
        "virtual_loop": {"rate_hz": rate_hz, "work_us": work_us, "cycles_due": int(due), "missed": int(missed), "overruns": int(overruns)},
        "cpu": cpu,
    }
