"""Telemetry configuration: the ``[telemetry]`` TOML table and the Zenoh session config.

Defaults keep everything on this machine: the controller's publisher *listens* on
``tcp/127.0.0.1:7461`` and connects nowhere; a bridge *connects* to that endpoint and listens
nowhere; multicast scouting and gossip are off on both sides, so Zenoh neither announces
itself nor discovers peers on any network. A user who wants telemetry on another machine
sets endpoints explicitly (TOML or ``--endpoint``).

TOML (all keys optional)::

    [telemetry]
    enabled = true
    robot = "dualv"                       # key expressions edcal/<robot>/...
    listen = ["tcp/127.0.0.1:7461"]       # where the controller's publisher listens
    connect = []                          # endpoints the publisher connects to (e.g. a router)
    batch_rows = 100                      # rows per batch sample (100 = 100 batches/s at 10 kHz)
    ring_capacity = 65536                 # rows in the shared-memory ring (power of two; 6.5 s at 10 kHz)
    flush_interval_s = 0.02               # a partial batch is sent once its oldest row is this old
    poll_interval_s = 0.002               # how long the publisher process sleeps when the ring is empty
    meta_interval_s = 1.0                 # run header period
    hold_until_subscriber_s = 0.0         # >0: do not publish before a subscriber matched (or this timeout)
    publisher_nice = 10                   # niceness of the publisher process (keeps it off the loop's back)
    publisher_cpus = []                   # CPU affinity of the publisher process ([] = auto: every CPU
                                          # no controller thread is pinned to, followed while running)
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields

from user_errors import ConfigError
from rt_controller.telemetry.wire import validate_robot_name

log = logging.getLogger(__name__)

DEFAULT_PORT = 7461
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"

_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "vsock", "serial")


def _check_endpoint(endpoint: object, what: str) -> str:
    """A Zenoh endpoint ``<protocol>/<address>``; ``ConfigError`` with a fix otherwise."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ConfigError(
            f"{what}: {endpoint!r} is not a Zenoh endpoint; write <protocol>/<address>, "
            f"for example {DEFAULT_ENDPOINT!r} or 'unixsock-stream//tmp/edcal.sock'"
        )
    proto = endpoint.split("/", 1)[0]
    if proto not in _PROTOCOLS:
        raise ConfigError(
            f"{what}: {endpoint!r} has protocol {proto!r}; Zenoh knows {', '.join(_PROTOCOLS)}"
        )
    return endpoint


def endpoint_is_local(endpoint: str) -> bool:
    """Whether an endpoint can only be reached from this machine (loopback IP or a local socket)."""
    proto, _, address = endpoint.partition("/")
    if proto in ("unixsock-stream", "unixpipe", "vsock"):
        return True
    host = address.split("?", 1)[0].split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def zenoh_config_json(*, listen: Sequence[str], connect: Sequence[str]) -> dict[str, str]:
    """The Zenoh config entries (key -> JSON5 value) of every session this project opens.

    Peer mode; exactly the given listen/connect endpoints (an empty ``listen`` means the
    session listens nowhere, not Zenoh's default of all interfaces); multicast scouting and
    gossip off; connection retries every 0.1-0.5 s so a bridge started before the controller
    attaches as soon as it appears, and re-attaches after a controller restart; Zenoh's
    shared-memory transport off.
    """
    return {
        "mode": '"peer"',
        "listen/endpoints": json.dumps(list(listen)),
        "connect/endpoints": json.dumps(list(connect)),
        "scouting/multicast/enabled": "false",
        "scouting/gossip/enabled": "false",
        "connect/retry": json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}),
        # Zenoh's own shared-memory transport would put files in /dev/shm that a killed
        # process leaves behind; batches are small enough to copy.
        "transport/shared_memory/enabled": "false",
    }


def make_zenoh_config(*, listen: Sequence[str], connect: Sequence[str]):
    """A ``zenoh.Config`` from :func:`zenoh_config_json`."""
    # Imported here, not at the top: the controller process imports this module for
    # TelemetryConfig but never opens a Zenoh session (its publisher process does), so it
    # does not load Zenoh at all.
    import zenoh

    cfg = zenoh.Config()
    for key, value in zenoh_config_json(listen=listen, connect=connect).items():
        cfg.insert_json5(key, value)
    return cfg


@dataclass(frozen=True)
class TelemetryConfig:
    """Validated settings of the controller-side publisher (see module docstring)."""

    enabled: bool = True
    robot: str = "dualv"
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    connect: tuple[str, ...] = ()
    batch_rows: int = 100
    ring_capacity: int = 65536
    flush_interval_s: float = 0.02
    poll_interval_s: float = 0.002
    meta_interval_s: float = 1.0
    hold_until_subscriber_s: float = 0.0
    publisher_nice: int = 10
    publisher_cpus: tuple[int, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        where = "[telemetry]"
        try:
            validate_robot_name(self.robot)
        except ValueError as exc:
            raise ConfigError(f"{where} robot: {exc}") from None
        for ep in self.listen:
            _check_endpoint(ep, f"{where} listen")
        for ep in self.connect:
            _check_endpoint(ep, f"{where} connect")
        if not self.listen and not self.connect:
            raise ConfigError(
                f"{where}: both listen and connect are empty, so no bridge could ever reach the "
                f"publisher; set listen = [{DEFAULT_ENDPOINT!r}] (the default) or enabled = false"
            )
        if not (1 <= self.batch_rows <= 10_000):
            raise ConfigError(f"{where} batch_rows = {self.batch_rows}: use 1..10000 (100 is a good value at 10 kHz)")
        cap = self.ring_capacity
        if cap < 2 * self.batch_rows or cap & (cap - 1) or cap > 1 << 24:
            raise ConfigError(
                f"{where} ring_capacity = {cap}: use a power of two between 2 * batch_rows and "
                f"16777216 (65536 holds 6.5 s at 10 kHz)"
            )
        for name in ("flush_interval_s", "poll_interval_s", "meta_interval_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 60):
                raise ConfigError(f"{where} {name} = {v!r}: use a positive number of seconds up to 60")
        v = self.hold_until_subscriber_s
        if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 3600):
            raise ConfigError(f"{where} hold_until_subscriber_s = {v!r}: use 0..3600 seconds")
        if not (0 <= self.publisher_nice <= 19):
            raise ConfigError(f"{where} publisher_nice = {self.publisher_nice}: use 0..19")
        if any((not isinstance(c, int)) or c < 0 for c in self.publisher_cpus):
            raise ConfigError(f"{where} publisher_cpus = {list(self.publisher_cpus)}: use CPU numbers >= 0")
        for ep in self.listen:
            if not endpoint_is_local(ep):
                log.warning("telemetry publisher will listen on %s, which is reachable from other machines", ep)

    @classmethod
    def from_mapping(cls, table: Mapping | None, *, where: str = "[telemetry]") -> "TelemetryConfig":
        """Validate a parsed ``[telemetry]`` TOML table (``None`` or ``{}`` gives the defaults)."""
        if table is None:
            return cls()
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where} must be a table, got {type(table).__name__}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(table) - set(known))
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known keys: {', '.join(known)}")
        defaults = cls()
        kwargs = {}
        for key, value in table.items():
            default = getattr(defaults, key)
            if key in ("listen", "connect", "publisher_cpus"):
                if isinstance(value, str) or not isinstance(value, Sequence):
                    raise ConfigError(f"{where} {key} must be a list, e.g. {key} = [{DEFAULT_ENDPOINT!r}]")
                value = tuple(value)
            elif isinstance(default, bool):
                if not isinstance(value, bool):
                    raise ConfigError(f"{where} {key} must be true or false, got {value!r}")
            elif isinstance(default, int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ConfigError(f"{where} {key} must be an integer, got {value!r}")
            elif isinstance(default, float):
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ConfigError(f"{where} {key} must be a number, got {value!r}")
                value = float(value)
            elif isinstance(default, str) and not isinstance(value, str):
                raise ConfigError(f"{where} {key} must be a string, got {value!r}")
            kwargs[key] = value
        return cls(**kwargs)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("listen", "connect", "publisher_cpus"):
            d[k] = list(d[k])
        return d


@dataclass(frozen=True)
class BridgeEndpoints:
    """Where a subscriber (bridge, ``edcal record``/``view``) opens its Zenoh session.

    By default it connects to the controller's default listen endpoint and listens nowhere.
    """

    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for ep in self.connect:
            _check_endpoint(ep, "--endpoint")
        for ep in self.listen:
            _check_endpoint(ep, "--listen")
        if not self.connect and not self.listen:
            raise ConfigError(f"no endpoint to reach the controller: pass --endpoint (default {DEFAULT_ENDPOINT})")

    @classmethod
    def from_args(cls, connect: Sequence[str] | None, listen: Sequence[str] | None = None) -> "BridgeEndpoints":
        return cls(connect=tuple(connect) if connect else (() if listen else (DEFAULT_ENDPOINT,)),
                   listen=tuple(listen or ()))


def add_publisher_arguments(parser) -> None:
    """``--telemetry-listen``, ``--telemetry-connect``, ``--telemetry-robot``, ``--no-telemetry``
    for a command that runs the controller (``edcal run``); see :func:`apply_publisher_arguments`."""
    g = parser.add_argument_group("telemetry (Zenoh)")
    g.add_argument("--telemetry-listen", action="append", metavar="E",
                   help=f"Zenoh endpoint the telemetry publisher listens on, repeatable (default {DEFAULT_ENDPOINT})")
    g.add_argument("--telemetry-connect", action="append", metavar="E",
                   help="Zenoh endpoint the telemetry publisher connects to (e.g. a router), repeatable")
    g.add_argument("--telemetry-robot", metavar="NAME", help="robot name in the key expressions edcal/<NAME>/...")
    g.add_argument("--no-telemetry", action="store_true", help="do not publish telemetry")


def apply_publisher_arguments(config: TelemetryConfig, args) -> TelemetryConfig:
    """``config`` (from the TOML table) with the command-line overrides of
    :func:`add_publisher_arguments` applied and validated."""
    table = config.to_dict()
    if getattr(args, "telemetry_listen", None):
        table["listen"] = list(args.telemetry_listen)
        if not getattr(args, "telemetry_connect", None):
            table["connect"] = []
    if getattr(args, "telemetry_connect", None):
        table["connect"] = list(args.telemetry_connect)
        if not getattr(args, "telemetry_listen", None):
            table["listen"] = []
    if getattr(args, "telemetry_robot", None):
        table["robot"] = args.telemetry_robot
    if getattr(args, "no_telemetry", False):
        table["enabled"] = False
    return TelemetryConfig.from_mapping(table, where="telemetry options")


def _parse_cpu_list(text: str) -> set[int]:
    cpus: set[int] = set()
    for part in text.strip().split(","):
        if not part:
            continue
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def available_cpus() -> set[int]:
    """CPUs this process group may use at all: the online CPUs, narrowed to the cgroup's
    cpuset when there is one (a container limited to some CPUs is not "pinned")."""
    try:
        cpus = _parse_cpu_list(open("/sys/devices/system/cpu/online").read())
    except (OSError, ValueError):
        cpus = set(range(os.cpu_count() or 1))
    try:
        lines = open("/proc/self/cgroup").read().splitlines()
    except OSError:
        lines = []
    candidates = []  # (cgroup root, relative path, file name): v1 cpuset first, then v2
    for line in lines:
        _hid, controllers, rel = line.split(":", 2)
        if "cpuset" in controllers.split(","):
            candidates.append(("/sys/fs/cgroup/cpuset", rel, "cpuset.effective_cpus"))
        elif controllers == "":
            candidates.append(("/sys/fs/cgroup", rel, "cpuset.cpus.effective"))
    for root, rel, name in candidates:
        parts = [p for p in rel.strip().split("/") if p]
        for depth in range(len(parts), -1, -1):
            path = "/".join([root, *parts[:depth], name])
            if os.path.exists(path):
                try:
                    eff = _parse_cpu_list(open(path).read())
                except (OSError, ValueError):
                    eff = set()
                if eff & cpus:
                    return cpus & eff
                break
    return cpus or set(range(os.cpu_count() or 1))
