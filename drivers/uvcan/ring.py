"""A byte queue in shared memory from one uvcan node to another: what a frame crosses instead
of a socket when both nodes can map it.

A connection between two nodes (:mod:`drivers.uvcan.bus`) may carry, instead of the frames
themselves, one memfd that both map: the sender appends the frames' bytes (the same
:mod:`.wire` stream a socket would carry) and the receiver takes them, with no system call on
either side while the receiver is awake. The socket stays, for what only the kernel can tell:
that the other node died (end of file), and to wake a receiver that went to sleep.

Layout (64-bit words; each counter alone on its cache line; the bytes from ``DATA_OFFSET``)::

    word 0   MAGIC                       word 8   head: bytes the receiver has taken
    word 1   capacity (a power of two)   word 16  tail: bytes the sender has appended
                                         word 24  1 while the receiver may sleep in the kernel

One writer per counter: the sender writes only ``tail``, the receiver only ``head`` and the
sleep flag, so neither needs a lock. A counter is read and written as one aligned 8-byte
item of a ``memoryview`` cast to ``'Q'`` (a single load or store), never with
:mod:`struct`, whose ``pack_into`` clears the bytes before it writes them: a reader in the
other process could see a zero or half a value. The sender publishes ``tail`` after the bytes
it covers and the receiver reads the bytes after ``tail``; the x86-64 memory model keeps
stores in order and loads in order, which is what makes that enough (:data:`SUPPORTED` is
False elsewhere, and the bus then keeps the frames on the socket).

Sleeping: a receiver about to wait sets the flag, then looks at ``tail`` once more; a sender
looks at the flag after publishing ``tail`` and, when it is set, writes one byte on the
socket. Each side puts a full memory barrier (:func:`fence`) between its store and its load,
so at least one of them sees the other's store: either the receiver finds the bytes or the
sender wakes it.
"""

from __future__ import annotations

import mmap
import os
import platform
import sys
import threading

#: Shared memory queues are used where the memory model makes the protocol above correct.
SUPPORTED = sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64") and hasattr(os, "memfd_create")

MAGIC = 0x31474E4952435655  # "UVCRING1" little-endian
DATA_OFFSET = 4096
MIN_CAPACITY = 4096
MAX_CAPACITY = 1 << 30
#: The default capacity: about 14,000 classic frames, 3,600 of CAN FD's largest.
DEFAULT_CAPACITY = 1 << 18
_HEAD, _TAIL, _SLEEPING = 8, 16, 24

_barrier = threading.Lock()
_POPULATE = getattr(mmap, "MAP_POPULATE", 0)


def fence() -> None:
    """A full memory barrier: taking and giving back a lock is an atomic read-modify-write
    (a ``lock``-prefixed instruction on x86-64), which no load passes."""
    _barrier.acquire()
    _barrier.release()


def capacity_for(queue_bytes: int | None) -> int:
    """The capacity (a power of two) of a queue at least ``queue_bytes`` deep."""
    if not queue_bytes:
        return DEFAULT_CAPACITY
    return max(MIN_CAPACITY, 1 << (int(queue_bytes) - 1).bit_length())


class RingError(ValueError):
    """A mapping that is not a queue of this layout, or counters no sender could have written."""


class _Mapped:
    """The mapping of one queue and its views (released before the mapping closes)."""

    def __init__(self, fd: int, capacity: int):
        self.capacity = capacity
        self.mask = capacity - 1
        # every page mapped now: a first touch of a fresh page is a fault, which would otherwise
        # land on the frames' path on each page of the queue's first lap
        self._map = mmap.mmap(fd, DATA_OFFSET + capacity, mmap.MAP_SHARED | _POPULATE, mmap.PROT_READ | mmap.PROT_WRITE)
        whole = memoryview(self._map)
        self.words = whole[:DATA_OFFSET].cast("Q")
        self.data = whole[DATA_OFFSET:]
        whole.release()

    def close(self) -> None:
        if self._map is not None:
            self.words.release()
            self.data.release()
            self._map.close()
            self._map = None

    @property
    def closed(self) -> bool:
        return self._map is None


class RingWriter(_Mapped):
    """The sending end: a new queue of ``capacity`` bytes; hand :attr:`fd` to the receiver."""

    def __init__(self, capacity: int = DEFAULT_CAPACITY):
        if capacity & (capacity - 1) or not MIN_CAPACITY <= capacity <= MAX_CAPACITY:
            raise ValueError(f"queue capacity must be a power of two from {MIN_CAPACITY} to {MAX_CAPACITY}, not {capacity}")
        fd = os.memfd_create("uvcan-queue", os.MFD_CLOEXEC)
        try:
            os.ftruncate(fd, DATA_OFFSET + capacity)
            super().__init__(fd, capacity)
        except BaseException:
            os.close(fd)
            raise
        self.fd = fd
        self.words[0] = MAGIC
        self.words[1] = capacity
        self._tail = 0

    def close_fd(self) -> None:
        """Close the file descriptor once the receiver has it (the mapping stays)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def close(self) -> None:
        self.close_fd()
        super().close()

    def write(self, frames) -> bool:
        """Append ``frames`` (a bytes-like of whole wire frames) whole, or nothing when the
        queue lacks the room (the receiver is behind): returns whether they went in."""
        n = len(frames)
        tail = self._tail
        capacity = self.capacity
        if n > capacity - (tail - self.words[_HEAD]):
            return False
        data = self.data
        start = tail & self.mask
        end = start + n
        if end <= capacity:
            data[start:end] = frames
        else:
            first = capacity - start
            view = memoryview(frames)
            data[start:] = view[:first]
            data[:n - first] = view[first:]
            view.release()
        tail += n
        self.words[_TAIL] = tail
        self._tail = tail
        return True

    def receiver_sleeping(self) -> bool:
        """Whether the receiver may be asleep (call after :func:`fence`)."""
        return self.words[_SLEEPING] != 0

    def backlog(self) -> int:
        """Bytes appended that the receiver has not taken yet."""
        return self._tail - self.words[_HEAD]


class RingReader(_Mapped):
    """The receiving end of the queue whose memfd ``fd`` a sender handed over (the fd is
    not kept). :raises RingError: for a mapping of another layout."""

    def __init__(self, fd: int):
        size = os.fstat(fd).st_size
        capacity = size - DATA_OFFSET
        if capacity < MIN_CAPACITY or capacity > MAX_CAPACITY or capacity & (capacity - 1):
            raise RingError(f"a shared queue of {size} bytes is not one of this uvcan version")
        super().__init__(fd, capacity)
        if self.words[0] != MAGIC or self.words[1] != capacity:
            self.close()
            raise RingError("a shared queue with the wrong magic or capacity: not one of this uvcan version")
        self._head = self.words[_HEAD]

    def ready(self) -> bool:
        """Whether bytes wait (one load)."""
        return self.words[_TAIL] != self._head

    def read_into(self, buf: bytearray) -> int:
        """Move up to ``len(buf)`` waiting bytes into ``buf``; their number (0: none).

        :raises RingError: when the counters say more than a queue can hold (a foreign or
            broken writer): the connection is to be closed.
        """
        head = self._head
        n = self.words[_TAIL] - head
        if n == 0:
            return 0
        capacity = self.capacity
        if not 0 < n <= capacity:
            raise RingError(f"a shared queue claims {n} bytes waiting in {capacity}")
        if n > len(buf):
            n = len(buf)
        data = self.data
        start = head & self.mask
        end = start + n
        if end <= capacity:
            buf[:n] = data[start:end]
        else:
            first = capacity - start
            buf[:first] = data[start:]
            buf[first:n] = data[:n - first]
        head += n
        self.words[_HEAD] = head
        self._head = head
        return n

    def set_sleeping(self, sleeping: bool) -> None:
        """Tell the sender whether to wake this receiver with a byte on the socket."""
        self.words[_SLEEPING] = 1 if sleeping else 0
