"""Benchmark of a lock-step run over the bus: what ``edcal bench`` reports as
``lockstep.realtime_factor``, several runs in a row.

    python benchmarks/bench_lockstep.py                       # 4 runs of 2 simulated s
    python benchmarks/bench_lockstep.py --runs 6 --duration 3 --json
    python benchmarks/bench_lockstep.py --runs 1 --profile-controller ctl.prof \\
        --emulator-wrap "py-spy record --native -o emu.svg --"

Each run is ``edcal emulate --lockstep`` in a child process and ``edcal.bus_run.run_over_bus``
in this one, over uvcan, pinned to two CPUs as ``edcal bench`` pins them (the emulator on the
second to last, the controller on the last). Reported per run: the real-time factor (simulated
seconds of the tracking phase per wall second), wall time per cycle [us], the cycle period's
percentiles as the emulator saw it (between SYNC arrivals, the whole run), the load average at
its start, the stall floor (a busy loop's time lost to gaps over 10 us) just before it, and a
reference workload's time (a fixed pure-Python loop, timed just before the run: this machine's
speed for this kind of code at that moment, which on a shared host moves by tens of per cent
within minutes); then the medians. Numbers are printed, never asserted.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import shlex
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edcal.bus_run import BusConnection, RealtimeHost, run_over_bus  # noqa: E402
from edcal.children import Child, edcal_argv  # noqa: E402
from edcal.runs import RunRequest  # noqa: E402
from host.stall_probe import busy_loop_floor  # noqa: E402
from rt_controller.lifecycle import LifecycleOptions  # noqa: E402


def _cpus():
    cpus = sorted(os.sched_getaffinity(0))
    return (cpus[-2], cpus[-1]) if len(cpus) >= 2 else (None, cpus[0])


def _py_spy(pid: int, out: str) -> subprocess.Popen:
    """py-spy sampling ``pid`` into ``out`` (collapsed stacks) until it is sent SIGINT."""
    return subprocess.Popen(["py-spy", "record", "--nonblocking", "--pid", str(pid), "--rate", "1000", "--format", "raw", "-o", out],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _stop_spy(spy: subprocess.Popen | None) -> None:
    if spy is not None:
        spy.send_signal(signal.SIGINT)
        spy.wait(60)


def reference_workload_ms() -> float:
    """The time of a fixed pure-Python loop (the shortest of three) [ms]."""
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        s = 0
        for i in range(300_000):
            s += i * i
        best = min(best, time.perf_counter() - t)
    return best * 1e3


def one_run(controller: str, duration: float, work: Path, tag: str, emulator_wrap: list[str],
            profile_controller: str | None, spy_prefix: str | None = None) -> dict:
    emu_cpu, ctl_cpu = _cpus()
    channel = f"bls{os.getpid() % 100000}{tag}"
    argv = edcal_argv("emulate", "--interface", "uvcan", "--channel", channel, "--quiet", "--lockstep",
                      "--json", str(work / f"emu-{channel}.json"))
    if emu_cpu is not None:
        argv += ["--cpu", str(emu_cpu)]
    emu = Child("emulator", emulator_wrap + argv, stdout=open(work / f"emu-{channel}.log", "w"),
                stderr=open(work / f"emu-{channel}.err", "w"))
    load = os.getloadavg()[0]
    floor = busy_loop_floor(1.0)
    reference_ms = reference_workload_ms()
    profiler = cProfile.Profile() if profile_controller else None
    spies = []
    try:
        if spy_prefix:
            spies = [_py_spy(emu.pid, f"{spy_prefix}-emulator.txt"), _py_spy(os.getpid(), f"{spy_prefix}-controller.txt")]
        if profiler is not None:
            profiler.enable()
        ls = run_over_bus(RunRequest(controller, "nominal", duration), BusConnection("uvcan", channel, sync_watchdog_ms=100.0),
                          lockstep=True, options=LifecycleOptions(max_missing_feedback=1000), host=RealtimeHost(cpu=ctl_cpu))
    finally:
        if profiler is not None:
            profiler.disable()
            profiler.dump_stats(profile_controller)
        for spy in spies:
            _stop_spy(spy)
        emu.stop(grace_s=30.0 if emulator_wrap else 5.0)
    factor = (ls["cycles"] / ls["rate_hz"]) / ls["wall_s"] if ls["wall_s"] > 0 else 0.0
    report = work / f"emu-{channel}.json"
    period = json.loads(report.read_text())["timing"]["sync_interval"] if report.exists() else None
    return {"realtime_factor": factor, "us_per_cycle": ls["wall_s"] / max(ls["cycles"], 1) * 1e6,
            "cycles": ls["cycles"], "wall_s": ls["wall_s"], "stop_reason": ls["stop_reason"],
            "rmse_xy_m": ls.get("rmse_xy_m"), "load_1min": load, "cycle_period_us": period,
            "stall_floor": floor, "reference_workload_ms": reference_ms}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--duration", type=float, default=2.0, help="simulated seconds of tracking per run (default 2)")
    p.add_argument("--controller", choices=("pd", "dcal", "edcal"), default="edcal")
    p.add_argument("--emulator-wrap", default="", help="a command line the emulator is run under (a profiler)")
    p.add_argument("--profile-controller", metavar="PATH", help="cProfile the controller's process into PATH")
    p.add_argument("--py-spy", metavar="PREFIX", help="sample both processes with py-spy into PREFIX-emulator.txt "
                   "and PREFIX-controller.txt (collapsed stacks; the whole run, start-up included)")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="edcal-bench-lockstep-"))
    wrap = shlex.split(args.emulator_wrap)
    runs = []
    for r in range(args.runs):
        runs.append(one_run(args.controller, args.duration, work, str(r), wrap, args.profile_controller, args.py_spy))
        if not args.json:
            x = runs[-1]
            p = x["cycle_period_us"]
            period = f"; period p50 {p['p50']:.1f}, p90 {p['p90']:.1f}, p99 {p['p99']:.1f} us" if p else ""
            print(f"run {r + 1}: {x['realtime_factor']:.3f} x real time, {x['us_per_cycle']:.1f} us per cycle{period} "
                  f"({x['cycles']} cycles, {x['stop_reason']}; load {x['load_1min']:.2f}, floor "
                  f"{100 * x['stall_floor']['lost_fraction_gaps_over_10us']:.2f} %, reference workload "
                  f"{x['reference_workload_ms']:.1f} ms)", flush=True)
    factors = [x["realtime_factor"] for x in runs]
    out = {"runs": runs, "median_realtime_factor": statistics.median(factors),
           "median_us_per_cycle": statistics.median(x["us_per_cycle"] for x in runs),
           "median_reference_workload_ms": statistics.median(x["reference_workload_ms"] for x in runs),
           "time": time.time()}
    if args.json:
        json.dump(out, sys.stdout, indent=1)
        print()
    else:
        print(f"median: {out['median_realtime_factor']:.3f} x real time, {out['median_us_per_cycle']:.1f} us per cycle "
              f"(reference workload {out['median_reference_workload_ms']:.1f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
