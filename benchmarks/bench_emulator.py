"""Benchmark of the emulator's per-SYNC path: processing time and lock-step cycles per second.

    python benchmarks/bench_emulator.py            # human-readable
    python benchmarks/bench_emulator.py --json     # one JSON document on stdout

All in one run, next to the machine's stall floor measured in the same run:

* stall floor: a busy loop reading ``time.perf_counter_ns()`` for ``--floor-seconds``; the
  fraction of time lost in gaps longer than 10 us, the gaps longer than 100 us per second and
  the longest gap (before and after the measurements).
* in-process per-SYNC cost (no inter-process receive path): the frames of a cycle (4 RPDO1 +
  SYNC) handed straight to the emulator's dispatcher, robot plant, TPDO2 out on a uvcan bus
  whose peer drains it; percentiles of the whole cycle and, from the emulator's histograms,
  of the SYNC's split: SYNC -> its 4 TPDO2 handed to the bus (plant.sample, packing, one
  ``send_many``), then the bookkeeping after them (RPDOs, state machines, plant.apply,
  protections, TPDO1/EMCY), the whole processing, the plant's part and the emulator's own.
* real time over uvcan between two processes: ``edcal emulate`` (real time, robot plant,
  spinning) and a master paced at ``--rate`` (SYNC at each period start, the 4 TPDO2 awaited
  until 80 % of the period, 4 RPDO1): feedback latency and late feedback on the master's side;
  SYNC interval, the same split, plant time against wall time and held / overwritten
  commands on the emulator's.
* lock-step over uvcan between two processes: ``edcal emulate --lockstep --plant robot`` in a
  child process (pinned to one CPU when there are two), the master in this one (the other
  CPU). Two masters in turn, each for ``--cycles`` cycles:
  ``minimal``: the fast path, ``send_many`` of 4 RPDO1 + SYNC, spin on ``recv_raw`` for the 4
  TPDO2 (the least a master can do);
  ``driver``: :class:`drivers.cia402.master.Cia402Master` ``write()`` + ``read()``.
  Reported: cycles per second and the master's round trip percentiles; then the emulator's own
  report (the SYNC's split as above, as seen by the emulator).

Numbers are printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402
import numpy as np  # noqa: E402

from drivers.cia402 import sdo  # noqa: E402
from drivers.cia402.master import Cia402Master  # noqa: E402
from drivers.cia402.setup import DriveSetup  # noqa: E402
from plant_emulator.emulator import Emulator  # noqa: E402
from plant_emulator.plant import build_plant  # noqa: E402

CPUS = sorted(os.sched_getaffinity(0))
#: The emulator's timing histograms of a SYNC (EmulatorReport.timing), in print order.
SPLIT = ("feedback", "bookkeeping", "processing", "plant", "own")
SPLIT_LABELS = {"feedback": "SYNC -> 4 TPDO2 handed to the bus", "bookkeeping": "bookkeeping after the TPDO2",
                "processing": "SYNC processing (all)", "plant": "  plant (sample + apply)",
                "own": "  emulator's own work"}


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def stall_floor(seconds: float) -> dict:
    """Time a busy loop loses to the machine (preemption, hypervisor, interrupts)."""
    from host.stall_probe import busy_loop_floor

    return busy_loop_floor(seconds)


def percentiles_us(samples_s) -> dict:
    a = np.asarray(samples_s) * 1e6
    if not len(a):
        return {"n": 0}
    p = np.percentile(a, [50, 90, 99, 99.9])
    return {"n": int(len(a)), "p50": float(p[0]), "p90": float(p[1]), "p99": float(p[2]),
            "p99_9": float(p[3]), "max": float(a.max())}


# -- in process ---------------------------------------------------------------------------------


def in_process(cycles: int) -> dict:
    channel = "b" + uuid.uuid4().hex[:8]
    plant = build_plant(None, "nominal", 1e-4)
    with can.Bus(interface="uvcan", channel=channel) as emu_bus, can.Bus(interface="uvcan", channel=channel) as peer:
        emu = Emulator(emu_bus, plant, cycle_period_s=1e-4)
        emu.start()
        dispatch = emu.router.dispatch  # the receive loop's entry point, minus the receive call
        clock = time.monotonic
        for nid in (1, 2, 3, 4):
            dispatch(0x600 + nid, 0, sdo.initiate_download_expedited(0x6060, 0, b"\x0a"), clock())
        dispatch(0x000, 0, b"\x01\x00", clock())
        for cw in (6, 7, 15):
            for nid in (1, 2, 3, 4):
                dispatch(0x200 + nid, 0, struct.pack("<Hi", cw, 0), clock())
            dispatch(0x080, 0, b"", clock())
        assert all(n.torque_enabled for n in emu.nodes)
        rpdos = [bytearray(struct.pack("<Hi", 0x0F, 100_000 * (i - 2))) for i in range(4)]
        drain = peer.recv_raw
        samples = np.empty(cycles)
        for k in range(cycles):
            t0 = clock()
            for i in range(4):
                dispatch(0x201 + i, 0, rpdos[i], t0)
            dispatch(0x080, 0, b"", clock())
            samples[k] = clock() - t0
            while drain() is not None:
                pass
        report = emu.report()
    return {"cycle": percentiles_us(samples), "emulator": {k: report.timing[k] for k in SPLIT}}


# -- two processes ------------------------------------------------------------------------------


def _emulator_process(channel: str, report: Path, cpu: int | None, lockstep: bool = True) -> subprocess.Popen:
    argv = [sys.executable, "-m", "edcal", "emulate", "--interface", "uvcan", "--channel", channel,
            "--plant", "robot", "--quiet", "--json", str(report)] + (["--lockstep"] if lockstep else [])
    if cpu is not None:
        argv += ["--cpu", str(cpu)]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _stop_emulator(proc: subprocess.Popen) -> str:
    """SIGTERM (it writes its report), SIGKILL after 30 s; returns its stderr."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err


def _emulator_report(report_path: Path, err: str, out: dict) -> dict | None:
    """The emulator's end report, its SYNC timing copied into ``out["emulator"]``; without a
    report, its stderr into ``out["emulator_error"]`` and None."""
    if not report_path.exists():
        out["emulator_error"] = err
        return None
    rep = json.loads(report_path.read_text())
    out["emulator"] = {k: rep["timing"][k] for k in ("sync_interval",) + SPLIT}
    return rep


def two_processes(cycles: int) -> dict:
    channel = "b" + uuid.uuid4().hex[:8]
    report_path = Path(tempfile.mkdtemp()) / "emulator.json"
    two_cpus = len(CPUS) >= 2
    out: dict = {"pinned": two_cpus}
    with can.Bus(interface="uvcan", channel=channel) as bus:
        # The child inherits this process's CPU set: start it before pinning this one.
        proc = _emulator_process(channel, report_path, CPUS[1] if two_cpus else None)
        if two_cpus:
            os.sched_setaffinity(0, {CPUS[0]})
        try:
            master = Cia402Master(bus, feedback_timeout_s=2.0, heartbeat_timeout_factor=20.0, sdo_timeout_s=2.0)
            master.discover(30.0)
            master.configure()
            master.start()
            master.enable()
            # minimal master: the frames of a cycle in one send_many, spin for the 4 TPDO2
            msgs = [can.Message(arbitration_id=0x200 + n, data=struct.pack("<Hi", 0x0F, 0), is_extended_id=False)
                    for n in (1, 2, 3, 4)]
            msgs.append(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            send_many, recv_raw = bus.send_many, bus.recv_raw
            clock = time.perf_counter
            samples = np.empty(cycles)
            lost = 0
            t_start = clock()
            for k in range(cycles):
                t0 = clock()
                send_many(msgs)
                got = 0
                give_up = t0 + 1.0
                while got < 4:
                    frame = recv_raw()
                    if frame is None:
                        if clock() > give_up:
                            lost += 1
                            break
                        continue
                    if 0x281 <= frame[0] <= 0x284:
                        got += 1
                samples[k] = clock() - t0
            wall = clock() - t_start
            out["minimal"] = {"cycles": cycles, "cycles_per_s": cycles / wall, "lost_cycles": lost,
                              "round_trip_us": percentiles_us(samples)}
            # the driver's cyclic path
            master.sync_count = 0
            samples = np.empty(cycles)
            tau = np.zeros(4, np.int64)
            t_start = clock()
            for k in range(cycles):
                t0 = clock()
                master.write(tau)
                master.read()
                samples[k] = clock() - t0
            wall = clock() - t_start
            out["driver"] = {"cycles": cycles, "cycles_per_s": cycles / wall, "round_trip_us": percentiles_us(samples)}
            master.disable()
            master.stop()
        finally:
            err = _stop_emulator(proc)
            if two_cpus:
                os.sched_setaffinity(0, set(CPUS))
    rep = _emulator_report(report_path, err, out)
    if rep is not None:
        out["emulator"]["syncs"] = rep["syncs"]
    return out


def real_time(cycles: int, rate_hz: float) -> dict:
    """The emulator in real time (robot plant, spinning) and a master paced at ``rate_hz``:
    SYNC at each period start, wait for the 4 TPDO2 until 80 % of the period, 4 RPDO1."""
    channel = "b" + uuid.uuid4().hex[:8]
    report_path = Path(tempfile.mkdtemp()) / "emulator.json"
    two_cpus = len(CPUS) >= 2
    period = 1.0 / rate_hz
    out: dict = {"pinned": two_cpus, "rate_hz": rate_hz}
    # Watchdogs far beyond this machine's stalls, so a stall does not end the run.
    setup = DriveSetup(cycle_period_us=round(period * 1e6), rpdo_watchdog_syncs=10000, sync_watchdog_periods=10000)
    with can.Bus(interface="uvcan", channel=channel) as bus:
        proc = _emulator_process(channel, report_path, CPUS[1] if two_cpus else None, lockstep=False)
        if two_cpus:
            os.sched_setaffinity(0, {CPUS[0]})
        try:
            master = Cia402Master(bus, setup=setup, feedback_timeout_s=0.5, heartbeat_timeout_factor=20.0,
                                  sdo_timeout_s=2.0)
            master.discover(30.0)
            master.configure()
            master.start()
            master.enable()
            sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
            rpdos = [can.Message(arbitration_id=0x200 + n, data=struct.pack("<Hi", 0x0F, 0), is_extended_id=False)
                     for n in (1, 2, 3, 4)]
            send, send_many, recv_raw = bus.send, bus.send_many, bus.recv_raw
            clock = time.perf_counter
            latency = []
            late = stale = 0
            t_next = clock()
            for k in range(cycles):
                while clock() < t_next:
                    frame = recv_raw()  # feedback of an earlier SYNC, after its deadline
                    if frame is not None and 0x281 <= frame[0] <= 0x284:
                        stale += 1
                t0 = clock()
                send(sync)
                got = 0
                deadline = t0 + 0.8 * period
                while got < 4:
                    frame = recv_raw()
                    if frame is None:
                        if clock() > deadline:
                            break
                        continue
                    if 0x281 <= frame[0] <= 0x284:
                        got += 1
                if got == 4:
                    latency.append(clock() - t0)
                else:
                    late += 1
                send_many(rpdos)
                t_next += period
                if clock() > t_next + 10 * period:
                    t_next = clock()  # after a long stall: start again rather than burst
            out["master"] = {"cycles": cycles, "feedback_late": late, "stale_frames": stale,
                             "feedback_latency_us": percentiles_us(latency)}
        finally:
            err = _stop_emulator(proc)
            if two_cpus:
                os.sched_setaffinity(0, set(CPUS))
    rep = _emulator_report(report_path, err, out)
    if rep is not None:
        for k in ("syncs", "plant_time_s", "wall_since_first_sync_s", "plant_advances", "rpdo_held", "rpdo_overwritten",
                  "bus_dropped_received"):
            out["emulator"][k] = rep[k]
        out["emulator"]["faults"] = sum(len(n["faults"]) for n in rep["nodes"])
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--cycles", type=int, default=20000, help="cycles per measurement")
    parser.add_argument("--rate", type=float, default=10000.0, help="real-time section: SYNC rate [Hz]")
    parser.add_argument("--floor-seconds", type=float, default=1.0, help="length of each stall-floor loop")
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")
    args = parser.parse_args(argv)
    if args.cycles < 100 or args.floor_seconds <= 0:
        parser.error("--cycles must be >= 100 and --floor-seconds > 0")
    os.environ.setdefault("UVCAN_DIR", tempfile.mkdtemp(prefix="bench-emulator-"))
    result = {"machine": {"cpus": CPUS, "python": sys.version.split()[0]}}
    log("stall floor ...")
    result["stall_floor"] = stall_floor(args.floor_seconds)
    log("in-process per-SYNC cost ...")
    result["in_process"] = in_process(args.cycles)
    log("lock-step over uvcan, two processes ...")
    result["two_processes"] = two_processes(args.cycles)
    log(f"real time at {args.rate:.0f} Hz, two processes ...")
    result["real_time"] = real_time(args.cycles, args.rate)
    log("stall floor again ...")
    result["stall_floor_after"] = stall_floor(args.floor_seconds)
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
        return 0
    _print(result)
    return 0


def _fmt(p: dict) -> str:
    if not p.get("n"):
        return "no samples"
    return (f"p50 {p['p50']:.1f}, p90 {p['p90']:.1f}, p99 {p['p99']:.1f}, p99.9 {p['p99_9']:.1f}, "
            f"max {p['max']:.1f} us (n {p['n']})")


def _print_split(timing: dict, indent: str) -> None:
    for k in SPLIT:
        print(f"{indent}{SPLIT_LABELS[k]:{38 - len(indent)}s}{_fmt(timing[k])}")


def _print(r: dict) -> None:
    for key, label in (("stall_floor", "stall floor before"), ("stall_floor_after", "stall floor after ")):
        f = r[key]
        print(f"{label}: {100 * f['lost_fraction_gaps_over_10us']:.2f} % lost in gaps > 10 us, "
              f"{f['gaps_over_100us_per_s']:.0f} gaps > 100 us per s, longest {f['longest_gap_us']:.0f} us "
              f"({f['seconds']} s busy loop)")
    ip = r["in_process"]
    print("in process (4 RPDO1 + SYNC dispatched, robot plant, 4 TPDO2 sent with send_many):")
    print(f"  {'whole cycle':36s}{_fmt(ip['cycle'])}")
    _print_split(ip["emulator"], "  ")
    tp = r["two_processes"]
    print(f"lock-step over uvcan, emulator and master in two processes "
          f"({'pinned to separate CPUs' if tp['pinned'] else 'one CPU, not pinned'}):")
    for name in ("minimal", "driver"):
        if name in tp:
            m = tp[name]
            lost = f", {m['lost_cycles']} lost" if m.get("lost_cycles") else ""
            print(f"  {name:8s} master: {m['cycles_per_s']:.0f} cycles/s{lost}; round trip {_fmt(m['round_trip_us'])}")
    if "emulator" in tp:
        e = tp["emulator"]
        print(f"  as seen by the emulator ({e['syncs']} SYNC, both masters):")
        _print_split(e, "    ")
    else:
        print(f"  emulator report missing: {tp.get('emulator_error', '')[-500:]}")
    rt = r["real_time"]
    print(f"real time at {rt['rate_hz']:.0f} Hz, robot plant, master paced by a spin wait "
          f"({'pinned to separate CPUs' if rt['pinned'] else 'one CPU, not pinned'}):")
    mm = rt["master"]
    print(f"  master: {mm['cycles']} SYNC, {mm['feedback_late']} with feedback later than 80 % of the period "
          f"({mm['stale_frames']} TPDO2 came after it); "
          f"SYNC -> 4th TPDO2 {_fmt(mm['feedback_latency_us'])}")
    if "emulator" in rt:
        e = rt["emulator"]
        print(f"  emulator: {e['syncs']} SYNC; plant time {e['plant_time_s']:.4f} s over "
              f"{e['wall_since_first_sync_s']:.4f} s of wall time, {e['plant_advances']} integrations between "
              f"SYNCs; {e['rpdo_held']} held commands, {e['rpdo_overwritten']} overwritten, {e['faults']} faults, "
              f"{e['bus_dropped_received']} frames lost in its receive queue")
        print(f"    {'SYNC interval':34s}{_fmt(e['sync_interval'])}")
        _print_split(e, "    ")
    else:
        print(f"  emulator report missing: {rt.get('emulator_error', '')[-500:]}")


if __name__ == "__main__":
    sys.exit(main())
