"""The receiving half of a uvcan node: its listening socket, the connections frames arrive on.

Every peer connects to this node's listening socket and writes its frames on that connection;
the own echo (``receive_own_messages``) is one more connection, from the node to itself. All
of them, the listener and an eventfd sit in one epoll set, whose fd is the bus's
``fileno()``. One ``recv_into`` takes everything a connection holds; the frames it holds
(delimited by their :mod:`.wire` header) wait in a short software queue, and the eventfd keeps
the epoll set readable while that queue is not empty, so select/asyncio users (python-can's
Notifier) never sleep on frames that were already read. The eventfd is kept so only once the
fd was handed out (:meth:`Receiver.fileno`): a node only read through ``recv``/``recv_raw``
(the cyclic loops) makes no system call for it, where a burst of a cycle's frames would cost
two (set on the first frame, clear on the last).

A connection starts with the sender's hello (one byte): ``S``, the frames follow on the
socket; or ``M`` with a memfd, the frames come through that shared memory queue
(:mod:`.ring`) and the socket carries only wake-up bytes and, when the sender dies, the end
of file. The queues are read before anything else, without a system call while frames wait;
a receive about to sleep marks them so their senders wake it (see :mod:`.ring`). Once
``fileno()`` was handed out they stay marked, so a select/asyncio user wakes for every frame.
"""

from __future__ import annotations

import collections
import errno
import os
import select
import socket
import time
from typing import Optional

from can import Message

from .. import frame
from . import wire
from .errors import UVCanClosedError
from .ring import RingError, RingReader, fence

_HEADER_SIZE = wire.HEADER_SIZE
_HEADER_UNPACK = wire.HEADER.unpack_from
_SEQ_MASK = wire.SEQ_MASK
_FLAG_REMOTE = frame.FLAG_REMOTE
_FD_MAX_LEN = frame.FD_MAX_LEN
_FLAG_BITS = frame.FLAG_BITS
_EPOLLIN = select.EPOLLIN
#: One read takes up to this much of a connection's queue (about 3,600 classic frames).
_RX_CHUNK = 65536
#: The connection's first byte: frames follow on the socket, or in the queue of the fd it carries.
HELLO_STREAM = b"S"
HELLO_MAPPED = b"M"
#: A sleeping receive looks at its shared queues at least this often [s]: a wake-up that could
#: only be lost to a memory model the queue does not support costs this much, not the timeout.
_RING_RECHECK_S = 0.01
#: A receive that finds its shared queues empty asks the kernel about its sockets (joins,
#: ends, hellos) at most this often [s], while every connection is a queue: that question is
#: a system call, and the queues are read on every call. Not much less often: that call is
#: also where a thread polling in a loop gives the interpreter lock to the process's other
#: threads (a master and an emulator in one process starve each other at 200 us).
_SOCKET_CHECK_S = 20e-6


class _Incoming:
    """One connection a frame stream arrives on, and what was left of its last read."""

    __slots__ = ("sock", "recv_into", "last_seq", "partial", "is_rx", "hello", "ring")

    def __init__(self, sock: socket.socket, is_rx: bool = True, hello: bool = False):
        self.sock = sock
        self.recv_into = sock.recv_into
        self.last_seq = -1
        self.partial = b""
        #: False for the own-echo connection (python-can's is_rx=False, no gap counting).
        self.is_rx = is_rx
        #: The sender's hello has not been read yet (a connection accepted from a peer).
        self.hello = hello
        #: The shared memory queue the frames come through (None: they come on the socket).
        self.ring: RingReader | None = None


class Receiver:
    """The incoming connections of one node, read through one epoll set.

    :param busy_poll_s: a receive that would block first polls without sleeping for up to
        this long [s] (0: sleep at once).

    One thread may receive at a time; :meth:`close` may come from another thread.
    """

    def __init__(self, busy_poll_s: float = 0.0):
        self._busy_poll_s = busy_poll_s
        #: What error messages call this node (the bus sets its channel description).
        self.label = "uvcan node"
        #: Set by :meth:`close`: a receive that starts or wakes afterwards raises.
        self.closed = False
        #: True while a thread is inside a receive (close() waits for it to let go).
        self.receiving = False
        #: Frames read, own echoes included; frames lost, from gaps in each sender's sequence.
        self.rx_frames = 0
        self.rx_dropped = 0
        self._incoming: dict[int, _Incoming] = {}
        #: The incoming connections whose frames come through a shared memory queue.
        self._mapped: list[_Incoming] = []
        self._next_socket_check = 0.0
        self._pending: collections.deque = collections.deque()
        self._rxbuf = bytearray(_RX_CHUNK)
        self._wake_set = False
        #: fileno() was handed out: someone may wait on the epoll set, keep the eventfd in step
        self._fd_watched = False
        self._listener: socket.socket | None = None
        self._listen_fd = -1
        self._wake_fd = -1
        self._epoll = select.epoll()
        try:
            self._wake_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
            self._epoll.register(self._wake_fd, _EPOLLIN)
        except BaseException:
            self._epoll.close()
            raise

    def add_echo(self, sock: socket.socket) -> None:
        """Read the own-echo connection too (its frames come with ``is_rx`` False)."""
        self._incoming[sock.fileno()] = _Incoming(sock, is_rx=False)
        self._epoll.register(sock.fileno(), _EPOLLIN)

    def listen(self, listener: socket.socket) -> None:
        """Accept the peers that connect to ``listener`` (a listening, non-blocking socket)."""
        self._listener = listener
        self._listen_fd = listener.fileno()
        self._epoll.register(self._listen_fd, _EPOLLIN)

    def fileno(self) -> int:
        """The epoll set's fd, or -1 once closed. From now on the set stays readable while
        frames wait in the software queue (the eventfd)."""
        if self._epoll.closed:
            return -1
        if not self._fd_watched:
            self._fd_watched = True
            for incoming in self._mapped:
                incoming.ring.set_sleeping(True)
            if self._pending and not self._wake_set:
                self._set_wake()
        return self._epoll.fileno()

    def next_frame(self, timeout: Optional[float]):
        """``(arbitration_id, flags, length, data, is_rx, timestamp)`` or None after ``timeout``."""
        pending = self._pending
        if not pending:
            self._fill(timeout)
            if not pending:
                return None
        frame = pending.popleft()
        if self._fd_watched:
            self._sync_wake(pending)
        return frame

    def take(self, timeout: Optional[float], limit: int):
        """Up to ``limit`` frames, oldest first, as ``(arbitration_id, flags, data)``: those
        already read, else what one wait of up to ``timeout`` finds ready (every ready
        connection read in one call each); an empty sequence after ``timeout``."""
        pending = self._pending
        direct = not pending and self._mapped and limit > 0 and not self._fd_watched
        if direct:
            # the cyclic path: the frames of the shared queues parsed straight into the
            # result, no software queue, no time stamp (this form carries none)
            out = self._take_mapped(limit)
            if out or (timeout is not None and timeout <= 0.0 and not self._sockets_due()):
                return out
        if not pending:
            self._fill(timeout, queues=not direct)
            if not pending:
                # the wait ended: a queue has frames (taken as above), or the timeout passed
                return self._take_mapped(limit) if direct and self._mapped else ()
        if len(pending) <= limit:
            out = [(f[0], f[1], f[3]) for f in pending]
            pending.clear()
        else:
            popleft = pending.popleft
            out = []
            for _ in range(limit):
                f = popleft()
                out.append((f[0], f[1], f[3]))
        if self._fd_watched:
            self._sync_wake(pending)
        return out

    def _fill(self, timeout: Optional[float], queues: bool = True) -> None:
        """Wait up to ``timeout`` for ready connections and read what they hold; with
        ``queues`` False the shared queues are only waited for, not read (the caller takes
        them, and has just found them empty)."""
        # Tells close() from another thread that this thread is using the sockets.
        self.receiving = True
        try:
            if self.closed:
                raise UVCanClosedError(f"recv on {self.label} after shutdown()")
            self._fill_now(timeout, queues)
        finally:
            self.receiving = False

    def _fill_now(self, timeout: Optional[float], queues: bool = True) -> None:
        if self._mapped and queues:
            if self._read_mapped():
                return
            if timeout is not None and timeout <= 0.0 and not self._sockets_due():
                return
        try:
            events = self._wait(timeout)
        except (ValueError, OSError):
            if self.closed:
                raise UVCanClosedError(f"{self.label} was shut down while receiving") from None
            raise
        if events:
            self._handle(events)
        if self._mapped and queues:
            self._read_mapped()

    def _handle(self, events: list) -> None:
        """Read the connections epoll found ready: frames, hellos, wake-up bytes, ends."""
        rxbuf = self._rxbuf
        incoming_map = self._incoming
        stamp = None
        fds = [fd for fd, _ in events]
        for fd in fds:
            incoming = incoming_map.get(fd)
            if incoming is None:
                if fd == self._listen_fd:
                    # A new peer may have written before we accepted: read it now too.
                    fds.extend(self._accept())
                continue
            if incoming.hello:
                self._read_hello(incoming)
                continue
            try:
                n = incoming.recv_into(rxbuf)
            except BlockingIOError:
                continue
            except OSError:
                n = 0
            if n == 0:
                if incoming.ring is not None:
                    self._read_ring(incoming, time.time())  # what the sender wrote before it left
                self._close_incoming(fd)
                continue
            if incoming.ring is not None:
                continue  # wake-up bytes: the frames are in the queue
            if stamp is None:
                stamp = time.time()
            self._parse(incoming, rxbuf, n, stamp)

    def _read_hello(self, incoming: _Incoming) -> None:
        """The first byte of an accepted connection: how its frames will come."""
        fd = incoming.sock.fileno()
        try:
            data, fds, _flags, _addr = socket.recv_fds(incoming.sock, _RX_CHUNK, 1)
        except BlockingIOError:
            return
        except OSError:
            data, fds = b"", []
        ring = None
        try:
            kind = data[:1]
            if kind == HELLO_MAPPED and len(fds) == 1:  # any bytes after it are wake-ups
                try:
                    ring = RingReader(fds[0])
                except (RingError, OSError, ValueError):
                    ring = None
            if ring is None and kind != HELLO_STREAM:
                self._close_incoming(fd)  # the peer left before its hello, or is no uvcan node
                return
        finally:
            for passed in fds:
                os.close(passed)
        incoming.hello = False
        if ring is not None:
            incoming.ring = ring
            ring.set_sleeping(self._fd_watched)
            self._mapped.append(incoming)
            return
        rest = len(data) - 1
        if rest:
            self._rxbuf[:rest] = data[1:]
            self._parse(incoming, self._rxbuf, rest, time.time())

    def _take_mapped(self, limit: int) -> list:
        """Up to ``limit`` of the frames the shared queues hold, as :meth:`take` returns them;
        the rest of a read that brought more wait in the software queue."""
        self.receiving = True
        try:
            if self.closed:
                raise UVCanClosedError(f"recv on {self.label} after shutdown()")
            out: list = []
            for incoming in self._mapped:
                if incoming.ring.ready():
                    self._read_ring(incoming, None, out, limit)
                    if len(out) >= limit:
                        break
            return out
        finally:
            self.receiving = False

    def _read_mapped(self) -> bool:
        """Take what every shared queue holds; whether any frame was queued."""
        before = len(self._pending)
        stamp = None
        for incoming in self._mapped:
            if incoming.ring.ready():
                if stamp is None:
                    stamp = time.time()
                self._read_ring(incoming, stamp)
        return len(self._pending) > before

    def _read_ring(self, incoming: _Incoming, stamp: float | None, out: list | None = None, limit: int = 0) -> None:
        """Take what ``incoming``'s queue holds into the software queue; with ``out``, into that
        list up to ``limit`` frames (see :meth:`_parse`)."""
        ring = incoming.ring
        rxbuf = self._rxbuf
        try:
            while True:
                n = ring.read_into(rxbuf)
                if n:
                    self._parse(incoming, rxbuf, n, stamp, out, limit)
                if n < _RX_CHUNK or incoming.ring is None or (out is not None and len(out) >= limit):
                    # less than a chunk: nothing more waited; or the stream was cut off as
                    # corrupt; or the take has its frames
                    return
        except RingError:
            self._close_incoming(incoming.sock.fileno())

    def _sockets_due(self) -> bool:
        """Whether a poll that found the queues empty should ask the kernel about the sockets:
        always while frames may come on one (a stream connection, the own echo, a hello not
        read yet), else every :data:`_SOCKET_CHECK_S`."""
        if len(self._incoming) > len(self._mapped):
            return True
        now = time.monotonic()
        if now < self._next_socket_check:
            return False
        self._next_socket_check = now + _SOCKET_CHECK_S
        return True

    def _mapped_ready(self) -> bool:
        for incoming in self._mapped:
            if incoming.ring.ready():
                return True
        return False

    def _wait(self, timeout: Optional[float]) -> list:
        """epoll events within ``timeout`` (spinning first for up to ``busy_poll_us``); returns
        early, with no events, when a shared queue has frames."""
        poll = self._epoll.poll
        if timeout is not None and timeout <= 0.0:
            return poll(0)
        mapped = self._mapped
        if self._busy_poll_s:
            events = poll(0)
            if events:
                return events
            start = now = time.monotonic()
            spin = self._busy_poll_s if timeout is None else min(self._busy_poll_s, timeout)
            while now - start < spin:
                if mapped:
                    if self._mapped_ready():
                        return []
                    if not self._sockets_due():
                        now = time.monotonic()
                        continue
                events = poll(0)
                if events:
                    return events
                now = time.monotonic()
            if timeout is not None:
                timeout = max(0.0, timeout - (now - start))
        if not mapped:
            return poll(-1 if timeout is None else timeout)
        return self._sleep_mapped(timeout)

    def _sleep_mapped(self, timeout: Optional[float]) -> list:
        """Sleep in epoll with the shared queues marked, so their senders wake this node."""
        mapped = self._mapped
        for incoming in mapped:
            incoming.ring.set_sleeping(True)
        try:
            fence()
            deadline = None if timeout is None else time.monotonic() + timeout
            poll = self._epoll.poll
            while True:
                if self._mapped_ready():
                    return []
                wait = _RING_RECHECK_S if deadline is None else min(_RING_RECHECK_S, deadline - time.monotonic())
                events = poll(max(0.0, wait))
                if events or (deadline is not None and time.monotonic() >= deadline):
                    return events
        finally:
            if not self._fd_watched:
                for incoming in mapped:
                    if incoming.ring is not None:
                        incoming.ring.set_sleeping(False)

    def _parse(self, incoming: _Incoming, buf, n: int, stamp: float | None, out: list | None = None,
               limit: int = 0) -> None:
        """Queue the whole frames in ``buf[:n]``; keep an incomplete last one for later. With
        ``out`` (and no ``stamp``), into that list as ``(arbitration_id, flags, data)`` until it
        holds ``limit`` frames, the frames after those into the software queue."""
        if incoming.partial:
            buf, n = self._joined(incoming, buf, n)
        raw = out is not None
        if not raw:
            out = self._pending
        before = len(out)
        room = limit - before if raw else -1  # -1: never full
        append = out.append
        is_rx = incoming.is_rx
        last = incoming.last_seq
        off = 0
        while n - off >= _HEADER_SIZE:
            seq, arbitration_id, flags, length = _HEADER_UNPACK(buf, off)
            if length > _FD_MAX_LEN:
                # Not a uvcan frame stream (corruption, or a foreign writer): cut it off.
                self._close_incoming(incoming.sock.fileno())
                return
            start = off + _HEADER_SIZE
            end = start if flags & _FLAG_REMOTE else start + length
            if end > n:
                break
            last = seq
            if raw:
                append((arbitration_id, flags, buf[start:end]))
            else:
                append((arbitration_id, flags, length, buf[start:end], is_rx, stamp))
            off = end
            room -= 1
            if not room and off < n:
                # enough for this take: the rest of the read as any read's
                self._parsed(incoming, buf, off, off, len(out) - before, last)
                self._parse(incoming, buf[off:n], n - off, time.time())
                return
        self._parsed(incoming, buf, off, n, len(out) - before, last)

    @staticmethod
    def _joined(incoming: _Incoming, buf, n: int):
        """``buf[:n]`` after what was left of the connection's last read."""
        joined = bytearray(incoming.partial) + buf[:n]
        incoming.partial = b""
        return joined, len(joined)

    def _parsed(self, incoming: _Incoming, buf, off: int, n: int, frames: int, last: int) -> None:
        """After a parse of ``buf[:n]`` that took ``frames`` frames up to ``off``, the last of
        sequence number ``last``: keep the incomplete rest, count the frames and the gaps."""
        if off < n:
            incoming.partial = bytes(buf[off:n])
        if incoming.is_rx and frames:
            previous = incoming.last_seq
            incoming.last_seq = last
            if previous >= 0:
                # the frames lost before and between these: the gaps of a sender's sequence
                # numbers add up to the distance from the last one seen, less the frames here
                self.rx_dropped += (last - previous - frames) & _SEQ_MASK
        self.rx_frames += frames

    def _sync_wake(self, pending) -> None:
        """Keep the epoll set readable exactly while frames already read wait in ``pending``."""
        if self._wake_set:
            if not pending:
                self._clear_wake()
        elif pending:
            self._set_wake()

    def _set_wake(self) -> None:
        os.eventfd_write(self._wake_fd, 1)
        self._wake_set = True

    def _clear_wake(self) -> None:
        try:
            os.eventfd_read(self._wake_fd)
        except BlockingIOError:
            pass
        self._wake_set = False

    def _accept(self) -> list[int]:
        """Accept every pending connection; return their fds."""
        accepted = []
        while True:
            try:
                conn, _ = self._listener.accept()
            except BlockingIOError:
                return accepted
            except OSError as exc:
                if exc.errno in (errno.ECONNABORTED, errno.EINTR):
                    continue
                return accepted
            conn.setblocking(False)
            fd = conn.fileno()
            self._incoming[fd] = _Incoming(conn, hello=True)
            self._epoll.register(fd, _EPOLLIN)
            accepted.append(fd)

    def _close_incoming(self, fd: int) -> None:
        incoming = self._incoming.pop(fd, None)
        if incoming is not None:
            try:
                self._epoll.unregister(fd)
            except OSError:
                pass
            incoming.sock.close()
            if incoming.ring is not None:
                self._mapped.remove(incoming)
                incoming.ring.close()
                incoming.ring = None

    def close(self) -> None:
        """Close every incoming connection, the listener, the eventfd and the epoll set.

        A thread blocked in a receive wakes up, sees the node closed and raises; this waits
        (up to 2 s) for it to let go of the sockets before closing them.
        """
        self.closed = True
        if self.receiving and self._wake_fd >= 0:
            os.eventfd_write(self._wake_fd, 1)
            deadline = time.monotonic() + 2.0
            while self.receiving and time.monotonic() < deadline:
                time.sleep(0.0005)
        socks = [self._listener] + [inc.sock for inc in self._incoming.values()]
        for sock in socks:
            if sock is not None:
                sock.close()
        for incoming in self._mapped:
            incoming.ring.close()
            incoming.ring = None
        self._mapped.clear()
        self._incoming.clear()
        self._pending.clear()
        self._listener = None
        if self._wake_fd >= 0:
            os.close(self._wake_fd)
            self._wake_fd = -1
        self._epoll.close()


if wire.FAST_MESSAGE:
    _new_message = Message.__new__

    def build_message(timestamp, arbitration_id, flags, length, data, channel, is_rx):
        extended, remote, error, fd, brs, esi = _FLAG_BITS[flags]
        msg = _new_message(Message)
        msg.timestamp = timestamp
        msg.arbitration_id = arbitration_id
        msg.is_extended_id = extended
        msg.is_remote_frame = remote
        msg.is_error_frame = error
        msg.channel = channel
        msg.dlc = length
        msg.data = data
        msg.is_fd = fd
        msg.is_rx = is_rx
        msg.bitrate_switch = brs
        msg.error_state_indicator = esi
        return msg

else:  # pragma: no cover - only with a python-can whose Message grew new attributes

    def build_message(timestamp, arbitration_id, flags, length, data, channel, is_rx):
        extended, remote, error, fd, brs, esi = _FLAG_BITS[flags]
        return Message(
            timestamp=timestamp,
            arbitration_id=arbitration_id,
            is_extended_id=extended,
            is_remote_frame=remote,
            is_error_frame=error,
            channel=channel,
            dlc=length,
            data=None if remote else data,
            is_fd=fd,
            is_rx=is_rx,
            bitrate_switch=brs,
            error_state_indicator=esi,
        )
