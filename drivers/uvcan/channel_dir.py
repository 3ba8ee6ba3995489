"""Where the nodes of a uvcan channel find each other: one directory per channel.

Layout under the endpoint directory (``uvcan_dir=`` bus option, else ``$UVCAN_DIR``, else
``$XDG_RUNTIME_DIR/uvcan``, else ``/tmp/uvcan-<uid>``)::

    <dir>/<channel>/generation      16 bytes, mmap'd by every node: magic, then a u64
                                    membership generation, bumped on every join and leave
    <dir>/<channel>/<pid>-<tag>.ep  one listening AF_UNIX SOCK_STREAM socket per node; a tag
                                    ending in ``m`` asks its senders for shared memory queues
    <dir>/<channel>/.<pid>-<tag>.tmp  a node being set up (bound, not yet listening)

A node binds under a hidden temporary name, listens, and only then renames the socket to
its ``.ep`` name, so a connect that is refused always means a dead node (never one that
has not called ``listen`` yet) and the stale file can be removed. Senders read the
generation from the shared mapping on every send (a memory read, no system call) and scan
this directory only when it has changed.
"""

from __future__ import annotations

import errno
import fcntl
import mmap
import os
import re
import secrets
import socket
import stat
import struct
import time
from pathlib import Path

from .errors import UVCanConfigError

ENV_DIR = "UVCAN_DIR"
GENERATION_FILE = "generation"
ENDPOINT_SUFFIX = ".ep"
MAPPED_SUFFIX = "m" + ENDPOINT_SUFFIX
TEMP_SUFFIX = ".tmp"
#: Changes whenever the wire format or this layout changes; nodes of different versions
#: on one channel would misread each other's frames.
MAGIC = b"UVCAN\x00\x02\x00"
_GEN = struct.Struct("<Q")
_GEN_OFFSET = len(MAGIC)
_GEN_FILE_SIZE = _GEN_OFFSET + _GEN.size
#: Where the generation lives in the mapping (senders compare these bytes on every send).
GENERATION_SLICE = slice(_GEN_OFFSET, _GEN_FILE_SIZE)
#: sockaddr_un.sun_path holds 108 bytes including the terminating NUL.
_MAX_SUN_PATH = 107

#: Same rule as a Linux network interface name (IFNAMSIZ - 1 = 15 characters), so a
#: configuration can switch between ``socketcan`` and ``uvcan`` without renaming.
CHANNEL_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,14}")


def validate_channel(channel: object) -> str:
    """Return ``channel`` if it is a usable channel name, else raise a clear error."""
    if channel is None:
        raise UVCanConfigError(
            "no uvcan channel given: pass channel='vcan0' (any name of 1 to 15 letters, "
            "digits, '_', '-', '.')"
        )
    if not isinstance(channel, str):
        raise UVCanConfigError(
            f"uvcan channel must be a string such as 'vcan0', not {type(channel).__name__} "
            f"{channel!r}"
        )
    if not CHANNEL_NAME.fullmatch(channel):
        raise UVCanConfigError(
            f"bad uvcan channel name {channel!r}: use 1 to 15 characters, letters, digits, "
            "'_', '-' or '.', starting with a letter or digit (like a Linux interface name, "
            "e.g. 'vcan0')"
        )
    return channel


def default_base_dir() -> Path:
    """The per-user endpoint directory used when neither ``uvcan_dir=`` nor $UVCAN_DIR is set."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime):
        return Path(runtime) / "uvcan"
    return Path("/tmp") / f"uvcan-{os.getuid()}"


def resolve_base_dir(explicit: str | os.PathLike | None) -> tuple[Path, bool]:
    """The endpoint directory and whether it is the default (which must be ours alone)."""
    # Absolute, so that processes started from different directories meet in one place.
    if explicit is not None and str(explicit) != "":
        return Path(explicit).expanduser().absolute(), False
    env = os.environ.get(ENV_DIR)
    if env:
        return Path(env).expanduser().absolute(), False
    return default_base_dir(), True


def ensure_base_dir(base: Path, is_default: bool) -> Path:
    """Create the endpoint directory (mode 0700) and check that it is usable."""
    try:
        base.mkdir(mode=0o700, parents=not is_default, exist_ok=True)
    except OSError as exc:
        raise UVCanConfigError(
            f"cannot create the uvcan endpoint directory {base}: {exc.strerror}; set "
            f"${ENV_DIR} or the bus option uvcan_dir= to a writable directory"
        ) from exc
    info = base.lstat()
    if not stat.S_ISDIR(info.st_mode):
        raise UVCanConfigError(f"uvcan endpoint path {base} exists but is not a directory")
    # As ssh treats its files: a directory someone else owns, or may write into, could let
    # them plant endpoints that capture or inject frames.
    if info.st_uid != os.getuid():
        where = f"remove it or set ${ENV_DIR} to a directory of your own" if is_default else \
            f"set ${ENV_DIR} (or uvcan_dir=) to a directory of your own"
        raise UVCanConfigError(
            f"uvcan endpoint directory {base} belongs to uid {info.st_uid}, not to you (uid {os.getuid()}); {where}")
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise UVCanConfigError(
            f"uvcan endpoint directory {base} is writable by group or others (mode {stat.S_IMODE(info.st_mode):04o}): "
            f"others could join or spoof its channels; run `chmod go-w {base}` or use a directory of your own")
    if not os.access(base, os.W_OK | os.X_OK):
        raise UVCanConfigError(f"uvcan endpoint directory {base} is not writable by you")
    return base


def list_channels(base: Path) -> list[str]:
    """Names of the channels that exist under ``base`` (sorted)."""
    try:
        entries = list(os.scandir(base))
    except OSError:
        return []
    return sorted(
        e.name
        for e in entries
        if CHANNEL_NAME.fullmatch(e.name) and os.path.exists(os.path.join(e.path, GENERATION_FILE))
    )


#: A channel directory untouched this long, with no endpoint of a live process, is stale.
STALE_AFTER_S = 60.0


def _owner_pid(name: str) -> int | None:
    """The pid in an endpoint's name (``<pid>-<tag>.ep``, ``.<pid>-<tag>.tmp``)."""
    text = name.lstrip(".").split("-", 1)[0]
    return int(text) if text.isdigit() else None


def remove_stale_channels(base: Path, keep: str | None = None, min_age_s: float = STALE_AFTER_S) -> list[str]:
    """Remove the channel directories under ``base`` that no live process uses: every endpoint
    in them belongs to a dead process (or there is none) and nothing changed in them for
    ``min_age_s`` (a node that is joining has just touched its directory). Such directories
    are what processes that ended, or were killed, leave behind. Returns the names removed."""
    removed = []
    now = time.time()
    for name in list_channels(base):
        if name == keep:
            continue
        path = base / name
        try:
            if now - path.stat().st_mtime < min_age_s:
                continue
            entries = [e.name for e in os.scandir(path)]
            if any((pid := _owner_pid(e)) is not None and _pid_alive(pid) for e in entries if e != GENERATION_FILE):
                continue
            # renamed first (atomic): a node that joins from now on makes a fresh directory
            hidden = base / f".stale-{name}-{os.getpid()}"
            os.rename(path, hidden)
            for e in os.scandir(hidden):
                os.unlink(e.path)
            os.rmdir(hidden)
            removed.append(name)
        except OSError:
            continue  # changed under us, or not ours to remove: leave it
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class ChannelDir:
    """One channel's directory: the shared generation counter and the endpoint names."""

    def __init__(self, base: Path, channel: str):
        self.path = base / channel
        try:
            self.path.mkdir(mode=0o700, exist_ok=True)
        except OSError as exc:
            raise UVCanConfigError(
                f"cannot create uvcan channel directory {self.path}: {exc.strerror}"
            ) from exc
        # Kept open so socket paths can be spelled /proc/self/fd/N/name when the real
        # path is longer than sockaddr_un allows (deep pytest tmp_path directories).
        self._dir_fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        self._gen_fd = -1
        self.generation_map: mmap.mmap | None = None
        try:
            self._open_generation()
        except BaseException:
            self.close()
            raise

    def _open_generation(self) -> None:
        gen_path = self.path / GENERATION_FILE
        fd = os.open(gen_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        self._gen_fd = fd
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                os.write(fd, MAGIC + _GEN.pack(0))
            elif size != _GEN_FILE_SIZE or os.pread(fd, len(MAGIC), 0) != MAGIC:
                raise UVCanConfigError(
                    f"{gen_path} was not written by this uvcan version (wrong size or magic); "
                    "stop every node of this channel and remove the directory "
                    f"{self.path}"
                )
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
        self.generation_map = mmap.mmap(fd, _GEN_FILE_SIZE, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)

    # -- generation ----------------------------------------------------------------------

    def read_generation(self) -> bytes:
        """The current generation as raw bytes (compare with ``!=``; no decoding needed)."""
        return self.generation_map[GENERATION_SLICE]

    def bump_generation(self) -> None:
        """Tell every node that membership changed (under the file lock: one writer at a time)."""
        fcntl.flock(self._gen_fd, fcntl.LOCK_EX)
        try:
            (value,) = _GEN.unpack_from(self.generation_map, _GEN_OFFSET)
            _GEN.pack_into(self.generation_map, _GEN_OFFSET, (value + 1) & 0xFFFFFFFFFFFFFFFF)
        finally:
            fcntl.flock(self._gen_fd, fcntl.LOCK_UN)

    # -- names ---------------------------------------------------------------------------

    def sock_path(self, name: str) -> str:
        """A path for bind/connect of ``name`` that fits in sockaddr_un."""
        full = os.path.join(self.path, name)
        if len(os.fsencode(full)) <= _MAX_SUN_PATH:
            return full
        return f"/proc/self/fd/{self._dir_fd}/{name}"

    @staticmethod
    def new_endpoint_name(mapped: bool = False) -> str:
        """A fresh endpoint name; ``mapped``: this node takes its frames from shared memory
        queues (the tag is hex digits, so the ``m`` after them cannot be part of it)."""
        return f"{os.getpid()}-{secrets.token_hex(6)}{'m' if mapped else ''}{ENDPOINT_SUFFIX}"

    @staticmethod
    def wants_mapped(name: str) -> bool:
        """Whether the node of endpoint ``name`` takes its frames from shared memory queues."""
        return name.endswith(MAPPED_SUFFIX)

    def create_listener(self, name: str, backlog: int = 256) -> socket.socket:
        """Bind and listen under a temporary name, then publish the socket as ``name``."""
        temp = "." + name[: -len(ENDPOINT_SUFFIX)] + TEMP_SUFFIX
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            listener.bind(self.sock_path(temp))
            listener.listen(backlog)
            listener.setblocking(False)
            os.rename(temp, name, src_dir_fd=self._dir_fd, dst_dir_fd=self._dir_fd)
        except OSError as exc:
            listener.close()
            self.unlink(temp)
            raise UVCanConfigError(
                f"cannot create a uvcan endpoint in {self.path}: {exc.strerror}"
            ) from exc
        return listener

    def endpoint_names(self) -> list[str]:
        """Names of the published endpoints; removes temporaries left by dead processes."""
        names = []
        for entry in os.scandir(self._dir_fd):
            name = entry.name
            if name.endswith(ENDPOINT_SUFFIX):
                names.append(name)
            elif name.endswith(TEMP_SUFFIX) and name.startswith("."):
                pid_text = name[1:].split("-", 1)[0]
                if pid_text.isdigit() and not _pid_alive(int(pid_text)):
                    self.unlink(name)
        return names

    def connect(self, name: str, sndbuf: int | None = None) -> socket.socket | None:
        """A non-blocking connection to endpoint ``name``, or None if it is gone or dead.

        A refused connection means nobody listens on that published name any more (its
        process died without cleaning up): the stale file is removed.
        """
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        sock.setblocking(False)
        if sndbuf:
            # The queue towards that peer: the kernel doubles this and caps it at
            # net.core.wmem_max.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
        try:
            sock.connect(self.sock_path(name))
        except OSError as exc:
            sock.close()
            if exc.errno == errno.ECONNREFUSED:
                self.unlink(name)
            # EAGAIN (backlog full: alive but not accepting) and ENOENT (left): skip it now;
            # the next generation change retries.
            return None
        return sock

    def unlink(self, name: str) -> None:
        try:
            os.unlink(name, dir_fd=self._dir_fd)
        except FileNotFoundError:
            pass

    def close(self) -> None:
        if self.generation_map is not None:
            self.generation_map.close()
            self.generation_map = None
        if self._gen_fd >= 0:
            os.close(self._gen_fd)
            self._gen_fd = -1
        if self._dir_fd >= 0:
            os.close(self._dir_fd)
            self._dir_fd = -1
