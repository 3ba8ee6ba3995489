"""Zenoh -> Rerun bridge: subscribe to a controller's telemetry, write it to Rerun.

The bridge runs in its own process (``edcal record`` / ``edcal view``), never in the
controller. It subscribes to ``edcal/<robot>/telemetry`` and ``edcal/<robot>/meta``
(:mod:`rt_controller.telemetry.wire`), accumulates the batches into blocks of a few thousand
rows and writes each block with one ``rr.send_columns`` per entity
(:class:`tools.recording.RecordingWriter`) to a ``.rrd`` file, a live viewer, a loopback gRPC
server, or several of them.

Loss accounting (:class:`LossAccounting`): a gap in the batch sequence numbers is a batch lost
between publisher and bridge; a gap in the cycle numbers is a cycle that never reached the
bridge (lost batch, or dropped at the controller's ring, which the batch header reports
separately). The bridge records one run: batches of another run id (a restarted controller)
are counted and ignored.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from rt_controller.telemetry.config import BridgeEndpoints, make_zenoh_config
from rt_controller.telemetry.record import CYCLE_DTYPE
from rt_controller.telemetry.wire import (
    BatchHeader,
    WireFormatError,
    decode_header,
    decode_meta,
    decode_rows,
    dtype_from_schema,
    meta_key,
    schema_hash,
    telemetry_key,
)

log = logging.getLogger("edcal.bridge")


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
    ring_dropped: int = 0  # rows the controller's ring dropped (from the batch headers)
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


@dataclass
class BridgeStatus:
    """A progress snapshot (passed to the progress callback about once a second)."""

    elapsed_s: float
    rows: int
    rows_written: int
    rate_rows_s: float
    meta: dict | None
    loss: LossAccounting


@dataclass
class BridgeResult:
    """What a bridge run did. ``reason``: ``ended`` (the run's end header arrived),
    ``duration``, ``stopped`` (Ctrl-C / stop event)."""

    reason: str
    elapsed_s: float
    rows_written: int
    loss: LossAccounting
    meta: dict | None
    rrd: str | None = None
    viewer: str | None = None
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "reason": self.reason,
            "elapsed_s": round(self.elapsed_s, 3),
            "rows_written": self.rows_written,
            "loss": self.loss.to_dict(),
            "meta": self.meta,
            "rrd": self.rrd,
            "viewer": self.viewer,
            "warnings": self.warnings,
        }


class TelemetryBridge:
    """Subscribes to one robot's telemetry and writes it to Rerun (see module docstring).

    ``rrd``: file to write; ``viewer_url``: a running viewer's gRPC URL
    (``rerun+http://127.0.0.1:9876/proxy``); ``serve``: ``(ip, port)`` of a gRPC server to host
    for viewers to connect to. At least one is needed.
    """

    def __init__(
        self,
        endpoints: BridgeEndpoints | None = None,
        *,
        robot: str = "dualv",
        rrd: str | Path | None = None,
        viewer_url: str | None = None,
        serve: tuple[str, int] | None = None,
        block_rows: int = 2500,
        block_interval_s: float = 0.25,
        meta_wait_s: float = 2.0,
        end_grace_s: float = 2.0,
        queue_batches: int = 4096,
        show_torque_input: bool = True,
        defer: bool = False,
        defer_max_rows: int = 2_000_000,
    ):
        if rrd is None and viewer_url is None and serve is None:
            raise ValueError("TelemetryBridge needs rrd, viewer_url or serve")
        self.endpoints = endpoints or BridgeEndpoints()
        self.robot = robot
        self.telemetry_key = telemetry_key(robot)
        self.meta_key = meta_key(robot)
        self.rrd = Path(rrd) if rrd is not None else None
        self.viewer_url = viewer_url
        self.serve = serve
        self.block_rows = block_rows
        self.block_interval_s = block_interval_s
        self.meta_wait_s = meta_wait_s
        self.end_grace_s = end_grace_s
        self.queue_batches = queue_batches
        self.show_torque_input = show_torque_input
        # defer: keep the rows in memory and write the recording when the run ends (or every
        # defer_max_rows rows), so the bridge takes almost no CPU while the loop runs.
        self.defer = defer
        self.defer_max_rows = defer_max_rows
        self.loss = LossAccounting()
        self.meta: dict | None = None
        self._latest_meta: dict | None = None  # written by the zenoh callback thread
        self._run_id: int | None = None
        self._dtype: np.dtype | None = None
        self._pending: list[np.ndarray] = []
        self._pending_rows = 0
        self._pending_since: float | None = None
        self._raw_backlog: list[bytes] = []  # batches that arrived before we could decode them
        self._writer = None
        self._rec = None
        self._warned: set[str] = set()
        self.warnings: list[str] = []
        self.stop_event = threading.Event()

    # -- small helpers -----------------------------------------------------------------
    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(message)
            log.warning("%s", message)

    def _on_meta_sample(self, sample) -> None:
        try:
            self._latest_meta = decode_meta(sample.payload.to_bytes())
        except WireFormatError as exc:
            self._warn_once("meta", f"ignored a bad run header: {exc}")

    def _take_meta(self) -> None:
        m = self._latest_meta
        if m is None or m is self.meta:
            return
        if self._run_id is not None and int(m.get("run_id", -1)) != self._run_id:
            return  # header of another run (or of a restarted controller): not ours
        self.meta = m  # before the first batch this is tentative; see _handle_payload
        if self._writer is not None:
            self._writer.set_meta(m)
        if m.get("state") == "ended" and m.get("last_batch_seq") is not None:
            self.loss.expected_last_batch_seq = int(m["last_batch_seq"])

    def _dtype_for(self, header: BatchHeader) -> np.dtype | None:
        if self._dtype is not None:
            return self._dtype
        m = self._latest_meta
        if m is not None and int(m.get("run_id", -1)) == header.run_id:
            dt = dtype_from_schema(m["schema"]["fields"])
            if schema_hash(dt) == header.schema_hash:
                return dt
            self._warn_once("schema", "run header schema does not match the batches' schema hash")
        if header.schema_hash == schema_hash(CYCLE_DTYPE):
            return CYCLE_DTYPE
        return None

    # -- the data path -----------------------------------------------------------------
    def _handle_payload(self, payload: bytes, now: float) -> None:
        try:
            header = decode_header(payload)
        except WireFormatError as exc:
            self.loss.malformed += 1
            self._warn_once("malformed", f"ignored a sample that is not a telemetry batch: {exc}")
            return
        if self._run_id is None:
            self._run_id = header.run_id
            if self.meta is not None and int(self.meta.get("run_id", -1)) != header.run_id:
                self.meta = None  # a header of an earlier run; wait for this run's
                self.loss.expected_last_batch_seq = None
            self._take_meta()
        elif header.run_id != self._run_id:
            self.loss.other_run += 1
            self._warn_once("other_run", "batches of another run arrived (controller restarted?); "
                                         "they are not recorded, start a new recording for that run")
            return
        if self._dtype is None:
            dt = self._dtype_for(header)
            if dt is None:
                self._raw_backlog.append(payload)  # wait for the run header's schema
                if len(self._raw_backlog) > 10 * self.queue_batches:
                    self._warn_once("noschema", "batches have an unknown schema and no run header arrived")
                    self._raw_backlog.clear()
                return
            self._dtype = dt
            backlog, self._raw_backlog = self._raw_backlog, []
            for old in backlog:
                self._handle_payload(old, now)
        try:
            rows = decode_rows(payload, header, self._dtype)
        except WireFormatError as exc:
            self.loss.malformed += 1
            self._warn_once("malformed", f"ignored a batch: {exc}")
            return
        if not self.loss.observe(header, rows["cycle"]):
            return
        self._pending.append(rows)
        self._pending_rows += len(rows)
        if self._pending_since is None:
            self._pending_since = now

    def _open_stream(self) -> None:
        if self._rec is not None:
            return
        from tools.recording import open_recording

        if self.rrd is not None:
            self.rrd.parent.mkdir(parents=True, exist_ok=True)
        meta = self.meta or {"robot": self.robot, "run_id": self._run_id if self._run_id is not None else "live"}
        self._rec = open_recording(meta, path=self.rrd, grpc_url=self.viewer_url, serve=self.serve,
                                   show_torque_input=self.show_torque_input)

    def _ensure_writer(self) -> None:
        if self._writer is not None:
            return
        from tools.recording import RecordingWriter

        self._open_stream()
        self._writer = RecordingWriter(self._rec, dtype=self._dtype, meta=self.meta)

    def _flush(self, now: float, *, force: bool = False) -> None:
        if not self._pending_rows:
            return
        if not force:
            if self.defer and self._pending_rows < self.defer_max_rows:
                return
            due = self._pending_rows >= self.block_rows or (now - self._pending_since) >= self.block_interval_s
            if not due:
                return
            # The lumped reference lines need the run header; give it a moment to arrive.
            if self.meta is None and now - self._pending_since < self.meta_wait_s:
                return
        self._ensure_writer()
        rows = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
        self._pending.clear()
        self._pending_rows = 0
        self._pending_since = None
        self._writer.write(rows)

    # -- main loop ---------------------------------------------------------------------
    def run(
        self,
        *,
        duration_s: float | None = None,
        progress: Callable[[BridgeStatus], None] | None = None,
        ready: threading.Event | None = None,
    ) -> BridgeResult:
        """Record until the run ends, ``duration_s`` passes, or :attr:`stop_event` is set
        (Ctrl-C also stops it cleanly). ``ready`` is set once subscribed."""
        import zenoh

        start = time.monotonic()
        try:
            session = zenoh.open(make_zenoh_config(listen=self.endpoints.listen, connect=self.endpoints.connect))
        except Exception as exc:
            from user_errors import UserError

            raise UserError(
                f"cannot open a Zenoh session (connect {list(self.endpoints.connect)}, listen "
                f"{list(self.endpoints.listen)}): {exc}; check the endpoints (--endpoint/--listen)"
            ) from None
        reason = "stopped"
        try:
            sub = session.declare_subscriber(self.telemetry_key, handler=zenoh.handlers.FifoChannel(self.queue_batches))
            msub = session.declare_subscriber(self.meta_key, self._on_meta_sample)
            if self.viewer_url is not None or self.serve is not None:
                self._open_stream()  # a live viewer sees the layout (and a server listens) right away
            if ready is not None:
                ready.set()
            self._query_meta(session)
            next_query = start + 1.0
            ended_at = None
            next_progress = start + 1.0
            rows_at_last = 0
            try:
                while True:
                    now = time.monotonic()
                    got = 0
                    while got < 200:  # drain what is queued, in bounded bites
                        sample = sub.try_recv()
                        if sample is None:
                            break
                        self._handle_payload(sample.payload.to_bytes(), now)
                        got += 1
                    self._take_meta()
                    if self.meta is None and now >= next_query:
                        self._query_meta(session)
                        next_query = now + 1.0
                    self._flush(now)
                    if progress is not None and now >= next_progress:
                        rate = (self.loss.rows - rows_at_last) / (now - next_progress + 1.0)
                        rows_at_last = self.loss.rows
                        next_progress = now + 1.0
                        progress(BridgeStatus(now - start, self.loss.rows, self._rows_written(), rate, self.meta, self.loss))
                    if self.stop_event.is_set():
                        reason = "stopped"
                        break
                    if duration_s is not None and now - start >= duration_s:
                        reason = "duration"
                        break
                    if self._run_ended():
                        if ended_at is None:
                            ended_at = now
                        exp = self.loss.expected_last_batch_seq
                        complete = exp is None or (self.loss.last_batch_seq is not None and self.loss.last_batch_seq >= exp)
                        if complete or now - ended_at >= self.end_grace_s:
                            # take whatever is still queued before stopping
                            while (sample := sub.try_recv()) is not None:
                                self._handle_payload(sample.payload.to_bytes(), now)
                            reason = "ended"
                            break
                    if got == 0:
                        time.sleep(0.002)
            except KeyboardInterrupt:
                reason = "stopped"
            self._take_meta()
            self._flush(time.monotonic(), force=True)
            if reason == "ended":
                self.loss.finish()
            try:
                sub.undeclare()
                msub.undeclare()
            except Exception:
                pass
        finally:
            session.close()
        return self._finish(reason, time.monotonic() - start)

    def _run_ended(self) -> bool:
        m = self.meta
        return m is not None and m.get("state") == "ended"

    def _query_meta(self, session) -> None:
        """Ask the publisher for the current run header (a late bridge need not wait for the
        periodic one). Non-blocking: replies arrive on a Zenoh thread."""

        def on_reply(reply) -> None:
            ok = getattr(reply, "ok", None)
            if ok is not None:
                self._on_meta_sample(ok)

        try:
            session.get(self.meta_key, on_reply, timeout=2.0)
        except Exception as exc:
            log.debug("meta query: %s", exc)

    def _rows_written(self) -> int:
        return self._writer.rows_written if self._writer is not None else 0

    def _finish(self, reason: str, elapsed: float) -> BridgeResult:
        if self._writer is None and (self.meta is not None or self._rec is not None or self.rrd is not None):
            # nothing arrived: still leave a valid (empty) recording with what we know
            self._dtype = self._dtype or CYCLE_DTYPE
            self._ensure_writer()
        result = BridgeResult(reason, elapsed, self._rows_written(), self.loss, self.meta,
                              str(self.rrd) if self.rrd else None, self.viewer_url, list(self.warnings))
        if self._writer is not None:
            if self.meta is not None:
                self._writer.set_meta(self.meta)
            self._writer.write_bridge_stats({"source": "bridge", "reason": reason, **self.loss.to_dict()})
            self._rec.flush()
            if self.serve is None:
                self._rec.disconnect()
        return result

    def close(self) -> None:
        """Shut down a recording stream kept alive for serving (``serve=...``)."""
        if self._rec is not None:
            self._rec.disconnect()
            self._rec = None


# ----------------------------------------------------------------------------- CLI helpers
def add_attach_arguments(p) -> None:
    """Options shared by ``edcal record`` and ``edcal view``."""
    from rt_controller.telemetry.config import DEFAULT_ENDPOINT

    p.add_argument("--robot", default="dualv", help="robot name in the key expressions edcal/<robot>/... (default: dualv)")
    p.add_argument("--endpoint", action="append", metavar="E",
                   help=f"Zenoh endpoint of the controller to connect to, repeatable (default: {DEFAULT_ENDPOINT}; "
                        "e.g. unixsock-stream//tmp/edcal.sock)")
    p.add_argument("--listen", action="append", metavar="E",
                   help="listen on this Zenoh endpoint instead (when the controller is configured to connect)")
    p.add_argument("--duration", type=_positive_seconds, metavar="S",
                   help="stop after S seconds (default: when the run ends, or Ctrl-C)")
    p.add_argument("--nice", type=int, default=0, metavar="N",
                   help="lower this process's priority by N (0-19), to leave CPU time to the loop")
    p.add_argument("--cpus", metavar="LIST", help="run on these CPUs only, e.g. 1 or 1,2 (default: any)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def apply_process_placement(args) -> None:
    """``--nice`` / ``--cpus``: keep the bridge off the control loop's CPU."""
    from user_errors import UserError

    if not 0 <= args.nice <= 19:
        raise UserError(f"--nice {args.nice}: use 0..19")
    if args.cpus:
        try:
            cpus = {int(c) for c in args.cpus.split(",")}
            os.sched_setaffinity(0, cpus)
        except ValueError:
            raise UserError(f"--cpus {args.cpus!r}: give CPU numbers separated by commas, e.g. 1 or 1,2") from None
        except OSError as exc:
            raise UserError(f"--cpus {args.cpus}: {exc.strerror}; this machine has CPUs "
                            f"{sorted(os.sched_getaffinity(0))}") from None
    if args.nice:
        os.nice(args.nice)


def _positive_seconds(text: str) -> float:
    import argparse
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r}: give a positive number of seconds")
    return v


def endpoints_from_args(args) -> BridgeEndpoints:
    from rt_controller.telemetry.wire import validate_robot_name

    from user_errors import UserError

    try:
        validate_robot_name(args.robot)
    except ValueError as exc:
        raise UserError(f"--robot: {exc}") from None
    endpoints = BridgeEndpoints.from_args(args.endpoint, args.listen)
    apply_process_placement(args)
    return endpoints


def progress_printer(enabled: bool):
    """A progress callback printing one status line on stderr (rewritten in place on a TTY)."""
    import sys

    if not enabled:
        return None
    tty = sys.stderr.isatty()
    last = [0.0]

    def show(s: BridgeStatus) -> None:
        if not tty and s.elapsed_s - last[0] < 5.0:
            return
        last[0] = s.elapsed_s
        who = ""
        if s.meta:
            who = " ".join(str(s.meta[k]) for k in ("controller", "scenario") if s.meta.get(k)) + ": "
        gaps = f", {s.loss.cycles_missing} cycles missing" if s.loss.lost else ""
        if s.rows == 0:
            line = f"[{s.elapsed_s:6.1f} s] waiting for telemetry..."
        else:
            line = f"[{s.elapsed_s:6.1f} s] {who}{s.rows} cycles, {s.rate_rows_s:.0f}/s{gaps}"
        print(("\r" + line.ljust(70)) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)

    return show


def run_with_sigint(bridge: TelemetryBridge, **kwargs) -> BridgeResult:
    """``bridge.run`` with Ctrl-C mapped to a clean stop (the recording is finished, not cut)."""
    import signal
    import sys

    def _stop(_sig, _frm):
        if bridge.stop_event.is_set():
            raise KeyboardInterrupt
        bridge.stop_event.set()

    try:
        old = signal.signal(signal.SIGINT, _stop)
    except ValueError:  # not the main thread
        old = None
    try:
        return bridge.run(**kwargs)
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
        if sys.stderr.isatty():
            print(file=sys.stderr)
