"""Benchmark of the telemetry path: its cost inside a 10 kHz loop, and the bridge's throughput.

    python benchmarks/bench_telemetry.py              # all parts, human-readable
    python benchmarks/bench_telemetry.py --json       # one JSON document on stdout
    python benchmarks/bench_telemetry.py --quick      # shorter runs

What it measures, all in one run, on the machine as it is (numbers are printed, never asserted):

1. Loop-side cost per cycle. A loop paced at ``--rate`` by busy-waiting on deadlines (as the
   real-time loop does), pinned to one CPU, with a busy competitor process pinned to the other
   CPU (standing in for the emulator). Per cycle it records the time spent handing over the
   row and how late the loop woke relative to its deadline. Variants, each ``--seconds`` long:

   - ``floor``: hand over nothing (the machine's stall floor, for the tails below);
   - ``ring``: the chosen design, ``TelemetryPublisher.push`` (shared-memory ring, publisher
     process draining it into Zenoh, a subscriber process attached);
   - ``ring-row``: the same through ``next_row()`` + 4 field writes + ``commit()``;
   - ``thread``: the alternative, a Python thread in the loop's process that takes batches
     from a queue and puts them to Zenoh (the loop copies its row into the batch);
   - ``inline``: the loop itself puts each 100-row batch to Zenoh.

   Reported: cost p50/p90/p99/p99.9/max [us], stalls per second (the loop lost more than
   100 us between two wake-ups) and the longest lateness [us]; compare each with ``floor``.

2. Bridge throughput into a .rrd file: ``RecordingWriter`` alone (rows/s and rows per CPU-second
   of the writing process, SDK threads included), and the whole path (publisher process ->
   Zenoh -> ``edcal record`` subprocess -> .rrd) with the producer pushing as fast as the ring
   lets it (``push_rows(wait=True)``).

3. Loss in a real-time run: ``--run-seconds`` (default 20) at ``--rate`` through the whole
   path into ``edcal record``, with the competitor busy on the other CPU; the bridge's loss
   accounting (batch and cycle gaps) and the controller-side drop count.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from rt_controller.telemetry import ring as R  # noqa: E402
from rt_controller.telemetry.config import make_zenoh_config  # noqa: E402
from rt_controller.telemetry.publisher import TelemetryPublisher  # noqa: E402
from rt_controller.telemetry.record import CYCLE_DTYPE, empty_records  # noqa: E402
from rt_controller.telemetry.wire import encode_batch, telemetry_key  # noqa: E402
from tools.recording import RecordingWriter, disable_rerun_analytics, open_recording  # noqa: E402

META = {"controller": "edcal", "scenario": "bench", "rate_hz": 10000.0, "theta_lumped": [2.111, 0.016865]}
PCTS = (50, 90, 99, 99.9)


def _cpus() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:
        return []


def _everywhere() -> None:
    """preexec_fn: a process started as from a user's shell (all CPUs), not pinned like us."""
    try:
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    except (AttributeError, OSError):
        pass


def start_competitor(cpu: int | None) -> subprocess.Popen:
    """A busy process standing in for the emulator on the other CPU."""
    code = "import os,sys\n" + (f"os.sched_setaffinity(0,{{{cpu}}})\n" if cpu is not None else "") + "while True: pass\n"
    return subprocess.Popen([sys.executable, "-c", code])


def start_counter(endpoint: str, robot: str) -> subprocess.Popen:
    """A subscriber process that counts telemetry samples (for the alternatives)."""
    code = f"""
import sys, time, zenoh
sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
from rt_controller.telemetry.config import make_zenoh_config
s = zenoh.open(make_zenoh_config(listen=[], connect=[{endpoint!r}]))
n = [0]
sub = s.declare_subscriber({telemetry_key(robot)!r}, lambda smp: n.__setitem__(0, n[0] + 1))
print("ready", flush=True)
sys.stdin.readline()
print(n[0], flush=True)
s.close()
"""
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                         preexec_fn=_everywhere)
    p.stdout.readline()
    return p


def stop_counter(p: subprocess.Popen) -> int:
    try:
        out, _ = p.communicate("\n", timeout=20)
        return int(out.strip().splitlines()[-1])
    except (subprocess.TimeoutExpired, ValueError, IndexError):
        p.kill()
        p.communicate()
        return -1


def paced_loop(op, n: int, rate: float) -> dict:
    """Run ``op(k)`` once per period for ``n`` periods; per-cycle cost and wake lateness."""
    clock = time.perf_counter_ns
    period = int(1e9 / rate)
    cost = np.empty(n, dtype=np.int64)
    late = np.empty(n, dtype=np.int64)
    t0 = clock() + 1_000_000
    for k in range(n):
        deadline = t0 + k * period
        now = clock()
        while now < deadline:
            now = clock()
        late[k] = now - deadline
        a = clock()
        op(k)
        cost[k] = clock() - a
    c_us = cost / 1e3
    l_us = late / 1e3
    # A stall: the loop lost more than 100 us between two wake-ups (lateness grew by that much).
    jumps = np.diff(l_us, prepend=0.0)
    return {
        "cycles": n,
        "cost_us": {f"p{p:g}": round(float(np.percentile(c_us, p)), 2) for p in PCTS} | {"max": round(float(c_us.max()), 1)},
        "stalls_over_100us_per_s": round(float(np.sum(jumps > 100)) / (n / rate), 1),
        "late_max_us": round(float(l_us.max()), 1),
    }


def loop_cost(seconds: float, rate: float, tmp: Path) -> dict:
    n = int(seconds * rate)
    recs = empty_records(n)
    recs["cycle"] = np.arange(n)
    recs["time"] = recs["cycle"] / rate
    out = {}

    out["floor"] = paced_loop(lambda k: None, n, rate)

    ep = f"unixsock-stream/{tmp / 'ring.sock'}"
    counter = start_counter(ep, "bench_ring")
    pub = TelemetryPublisher.start({"listen": [ep], "hold_until_subscriber_s": 10.0}, robot="bench_ring", meta=META)
    time.sleep(0.5)
    res = paced_loop(lambda k: pub.push(recs, k), n, rate)
    stats = pub.close()
    res["received_batches"] = stop_counter(counter)
    res["stats"] = stats.to_dict()
    out["ring"] = res

    ep = f"unixsock-stream/{tmp / 'ring2.sock'}"
    counter = start_counter(ep, "bench_row")
    pub = TelemetryPublisher.start({"listen": [ep], "hold_until_subscriber_s": 10.0}, robot="bench_row", meta=META)
    time.sleep(0.5)
    q = np.zeros(4)

    def fill(k):
        row = pub.next_row()
        row["cycle"] = k
        row["time"] = k * 1e-4
        row["q"] = q
        row["torque"] = q
        pub.commit()

    res = paced_loop(fill, n, rate)
    stats = pub.close()
    res["received_batches"] = stop_counter(counter)
    res["stats"] = stats.to_dict()
    out["ring-row"] = res

    out["thread"] = _alternative_thread(recs, n, rate, tmp)
    out["inline"] = _alternative_inline(recs, n, rate, tmp)
    return out


def _zenoh_publisher(ep: str, robot: str):
    s = zenoh.open(make_zenoh_config(listen=[ep], connect=[]))
    p = s.declare_publisher(telemetry_key(robot), congestion_control=zenoh.CongestionControl.BLOCK)
    return s, p


def _alternative_thread(recs, n, rate, tmp) -> dict:
    ep = f"unixsock-stream/{tmp / 'thread.sock'}"
    s, p = _zenoh_publisher(ep, "bench_thread")
    counter = start_counter(ep, "bench_thread")
    time.sleep(0.5)
    batch = 100
    bufs = [empty_records(batch) for _ in range(256)]
    qq: queue.SimpleQueue = queue.SimpleQueue()
    seq = [0]

    def worker():
        while True:
            item = qq.get()
            if item is None:
                return
            b = bufs[item]
            p.put(encode_batch(b, run_id=1, batch_seq=seq[0]))
            seq[0] += 1

    th = threading.Thread(target=worker, daemon=True)
    th.start()

    def op(k):
        i = (k // batch) % len(bufs)
        bufs[i][k % batch] = recs[k]
        if k % batch == batch - 1:
            qq.put(i)

    res = paced_loop(op, n, rate)
    qq.put(None)
    th.join(10)
    s.close()
    res["received_batches"] = stop_counter(counter)
    return res


def _alternative_inline(recs, n, rate, tmp) -> dict:
    ep = f"unixsock-stream/{tmp / 'inline.sock'}"
    s, p = _zenoh_publisher(ep, "bench_inline")
    counter = start_counter(ep, "bench_inline")
    time.sleep(0.5)
    batch = 100

    def op(k):
        if k % batch == batch - 1:
            p.put(encode_batch(recs[k - batch + 1 : k + 1], run_id=1, batch_seq=k // batch))

    res = paced_loop(op, n, rate)
    s.close()
    res["received_batches"] = stop_counter(counter)
    return res


# ----------------------------------------------------------------------------- bridge
def writer_throughput(rows: int, block: int, tmp: Path) -> dict:
    recs = empty_records(rows)
    recs["cycle"] = np.arange(rows)
    recs["time"] = recs["cycle"] * 1e-4
    recs["q"] = np.sin(recs["time"])[:, None]
    path = tmp / "writer.rrd"
    c0, t0 = time.process_time(), time.perf_counter()
    rec = open_recording(META, path=path)
    w = RecordingWriter(rec, meta=META)
    for s in range(0, rows, block):
        w.write(recs[s : s + block])
    rec.flush()
    rec.disconnect()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"rows": rows, "block_rows": block, "rows_per_s": round(rows / wall), "rows_per_cpu_s": round(rows / cpu),
            "bytes_per_row": round(path.stat().st_size / rows, 1)}


def _record_subprocess(rrd: Path, ep: str, robot: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "edcal", "record", "--rrd", str(rrd), "--robot", robot,
                             "--endpoint", ep, "--duration", "600", "--json", "--force"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_everywhere)


def pipeline_throughput(rows: int, tmp: Path) -> dict:
    ep = f"unixsock-stream/{tmp / 'tp.sock'}"
    rrd = tmp / "tp.rrd"
    rec = _record_subprocess(rrd, ep, "bench_tp")
    recs = empty_records(rows)
    recs["cycle"] = np.arange(rows)
    recs["time"] = recs["cycle"] * 1e-4
    pub = TelemetryPublisher.start({"listen": [ep], "hold_until_subscriber_s": 30.0}, robot="bench_tp", meta=META)
    pub.wait_ready(10)
    while pub.stats().publisher_status == "ready" and not _matched(pub):
        time.sleep(0.01)
    t0 = time.perf_counter()
    pub.push_rows(recs, wait=True)
    stats = pub.close()
    out, err = rec.communicate(timeout=600)
    wall = time.perf_counter() - t0
    res = json.loads(out) if out.strip() else {"error": err[-500:]}
    return {"rows": rows, "wall_s": round(wall, 2), "rows_per_s_end_to_end": round(rows / wall),
            "publisher": stats.to_dict(), "bridge_rows_written": res.get("rows_written"),
            "bridge_loss": res.get("loss")}


def _matched(pub: TelemetryPublisher) -> bool:
    w = pub._writer  # noqa: SLF001 - benchmark peeks at the ring header
    return w is not None and w.header(R.MATCHED) == 1


def _cpu_seconds(pid: int | None) -> float | None:
    """User + system CPU time of process ``pid`` so far (Linux /proc), None if unreadable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, TypeError):
        return None


def realtime_run(seconds: float, rate: float, tmp: Path) -> dict:
    n = int(seconds * rate)
    ep = f"unixsock-stream/{tmp / 'rt.sock'}"
    rrd = tmp / "rt.rrd"
    rec = _record_subprocess(rrd, ep, "bench_rt")
    recs = empty_records(n)
    recs["cycle"] = np.arange(n)
    recs["time"] = recs["cycle"] / rate
    pub = TelemetryPublisher.start({"listen": [ep], "hold_until_subscriber_s": 30.0}, robot="bench_rt", meta=META)
    deadline = time.monotonic() + 30
    while not _matched(pub) and time.monotonic() < deadline:
        time.sleep(0.01)
    cpu0, t0 = _cpu_seconds(pub.pid), time.perf_counter()
    res = paced_loop(lambda k: pub.push(recs, k), n, rate)
    # Read before close(): the publisher's CPU while the loop ran (encoding and puts included),
    # not its start-up (imports, session open) nor its draining of the tail.
    cpu1, t1 = _cpu_seconds(pub.pid), time.perf_counter()
    stats = pub.close()
    out, err = rec.communicate(timeout=300)
    bridge = json.loads(out) if out.strip() else {"error": err[-500:]}
    return {"seconds": seconds, "rate_hz": rate, "loop": res, "publisher": stats.to_dict(),
            "bridge_rows_written": bridge.get("rows_written"), "bridge_loss": bridge.get("loss"),
            "rrd_bytes": rrd.stat().st_size if rrd.exists() else None,
            "publisher_cpu_s_per_s": None if cpu0 is None or cpu1 is None else round((cpu1 - cpu0) / (t1 - t0), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=10000.0)
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each loop-cost variant")
    ap.add_argument("--run-seconds", type=float, default=20.0, help="length of the real-time loss run")
    ap.add_argument("--rows", type=int, default=200_000, help="rows for the throughput parts")
    ap.add_argument("--quick", action="store_true", help="1 s variants, 5 s run, 50k rows")
    ap.add_argument("--no-competitor", action="store_true", help="do not load the other CPU")
    ap.add_argument("--only", choices=("loop", "throughput", "realtime"), help="run this part only")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.seconds, args.run_seconds, args.rows = 1.0, 5.0, 50_000
    cpus = _cpus()
    loop_cpu = cpus[0] if cpus else None
    other = cpus[1] if len(cpus) > 1 else None
    disable_rerun_analytics()
    competitor = None if args.no_competitor else start_competitor(other)
    report: dict = {"cpus": cpus, "competitor_cpu": None if args.no_competitor else other, "row_bytes": CYCLE_DTYPE.itemsize}
    try:
        if loop_cpu is not None:
            os.sched_setaffinity(0, {loop_cpu})
        with tempfile.TemporaryDirectory(prefix="bench_tlm_") as d:
            tmp = Path(d)
            if args.only in (None, "loop"):
                report["loop_cost"] = loop_cost(args.seconds, args.rate, tmp)
            if cpus:
                os.sched_setaffinity(0, set(cpus))
            if args.only in (None, "throughput"):
                report["writer"] = writer_throughput(args.rows, 2500, tmp)
                report["pipeline"] = pipeline_throughput(args.rows, tmp)
            if loop_cpu is not None:
                os.sched_setaffinity(0, {loop_cpu})
            if args.only in (None, "realtime"):
                report["realtime_run"] = realtime_run(args.run_seconds, args.rate, tmp)
    finally:
        if competitor is not None:
            competitor.kill()
            competitor.wait()
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    _print(report)
    return 0


def _print(r: dict) -> None:
    print(f"row size {r['row_bytes']} B; CPUs {r['cpus']}; competitor busy on CPU {r['competitor_cpu']}")
    if "loop_cost" in r:
        _print_loop(r)
    if "writer" in r:
        _print_throughput(r)
    if "realtime_run" in r:
        _print_realtime(r)


def _print_loop(r: dict) -> None:
    print("\n1. loop-side cost per cycle [us]; stalls/s = times the loop lost > 100 us between wake-ups")
    print(f"   {'variant':10s} {'p50':>7s} {'p90':>7s} {'p99':>7s} {'p99.9':>7s} {'max':>8s} {'stalls/s':>9s} {'late max':>9s}")
    for name, v in r["loop_cost"].items():
        c = v["cost_us"]
        print(f"   {name:10s} {c['p50']:7.2f} {c['p90']:7.2f} {c['p99']:7.2f} {c['p99.9']:7.2f} {c['max']:8.1f} "
              f"{v['stalls_over_100us_per_s']:9.1f} {v['late_max_us']:9.1f}"
              + (f"   stats: dropped {v['stats']['dropped']}, published {v['stats']['published']}" if "stats" in v else ""))


def _print_throughput(r: dict) -> None:
    w = r["writer"]
    print(f"\n2. RecordingWriter -> .rrd: {w['rows_per_s']} rows/s wall, {w['rows_per_cpu_s']} rows per CPU-s, "
          f"{w['bytes_per_row']} B/row (blocks of {w['block_rows']})")
    p = r["pipeline"]
    print(f"   publisher -> zenoh -> edcal record -> .rrd, as fast as possible: {p['rows_per_s_end_to_end']} rows/s "
          f"({p['rows']} rows in {p['wall_s']} s; written {p['bridge_rows_written']}, "
          f"lost: {(p['bridge_loss'] or {}).get('lost')})")


def _print_realtime(r: dict) -> None:
    rt = r["realtime_run"]
    loss = rt["bridge_loss"] or {}
    print(f"\n3. {rt['seconds']:g} s at {rt['rate_hz']:g} Hz through the whole path: written {rt['bridge_rows_written']} of "
          f"{rt['loop']['cycles']} cycles; ring dropped {rt['publisher']['dropped']}; batches missing "
          f"{loss.get('batches_missing')}; cycles missing {loss.get('cycles_missing')}; lost: {loss.get('lost')}")
    c = rt["loop"]["cost_us"]
    print(f"   push cost in that run: p50 {c['p50']} p99 {c['p99']} p99.9 {c['p99.9']} max {c['max']} us; "
          f"stalls/s {rt['loop']['stalls_over_100us_per_s']}; .rrd {rt['rrd_bytes']} bytes")
    print(f"   publisher process CPU while the loop ran: {rt['publisher_cpu_s_per_s']} CPU-s per s of run")


if __name__ == "__main__":
    sys.exit(main())
