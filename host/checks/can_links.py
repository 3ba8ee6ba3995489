"""The CAN network interfaces of a host, as SocketCAN reports them (sysfs and ``ip -json``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from host.checks.model import HostReader

ARPHRD_CAN = 280  # /sys/class/net/*/type of a CAN interface (include/uapi/linux/if_arp.h)


@dataclass(frozen=True)
class CanInterface:
    """What SocketCAN reports about one CAN network interface."""

    name: str
    kind: str | None  # "can" (a real controller), "vcan", "vxcan", ... (ip's info_kind)
    up: bool
    operstate: str | None
    state: str | None  # ERROR-ACTIVE, ERROR-WARNING, ERROR-PASSIVE, BUS-OFF, STOPPED
    bitrate: int | None
    data_bitrate: int | None
    fd: bool
    restart_ms: int | None
    txqueuelen: int | None
    ctrlmode: tuple[str, ...] = field(default=())

    @property
    def virtual(self) -> bool:
        return self.kind not in (None, "can")


def can_interfaces(reader: HostReader) -> list[CanInterface]:
    """The CAN interfaces of the host: sysfs type 280, details from ``ip -details -json``."""
    names = []
    for entry in sorted(reader.listdir("/sys/class/net") or []):
        kind = (reader.read(f"/sys/class/net/{entry}/type") or "").strip()
        if kind == str(ARPHRD_CAN):
            names.append(entry)
    details: dict[str, dict] = {}
    result = reader.run(["ip", "-details", "-json", "link", "show"])
    if result is not None and result.returncode == 0:
        try:
            for link in json.loads(result.stdout or "[]"):
                if isinstance(link, dict) and link.get("link_type") == "can":
                    details[link.get("ifname", "")] = link
        except (json.JSONDecodeError, TypeError):
            details = {}
    for name in details:
        if name and name not in names:
            names.append(name)
    return [_interface(reader, name, details.get(name, {})) for name in names]


def _as_int(value) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _interface(reader: HostReader, name: str, link: dict) -> CanInterface:
    linkinfo = link.get("linkinfo") or {}
    info = linkinfo.get("info_data") or {}
    flags = link.get("flags") or []
    operstate = link.get("operstate") or (reader.read(f"/sys/class/net/{name}/operstate") or "").strip() or None
    sys_flags = _as_int_hex(reader.read(f"/sys/class/net/{name}/flags"))
    up = "UP" in flags if flags else bool(sys_flags is not None and sys_flags & 0x1)
    txq = _as_int(link.get("txqlen"))
    if txq is None:
        txq = _as_int((reader.read(f"/sys/class/net/{name}/tx_queue_len") or "").strip())
    ctrlmode = tuple(str(m) for m in (info.get("ctrlmode") or []))
    return CanInterface(
        name=name,
        kind=linkinfo.get("info_kind"),
        up=up,
        operstate=operstate,
        state=info.get("state"),
        bitrate=_as_int((info.get("bittiming") or {}).get("bitrate")),
        data_bitrate=_as_int((info.get("data_bittiming") or {}).get("bitrate")),
        fd="FD" in ctrlmode,
        restart_ms=_as_int(info.get("restart_ms")),
        txqueuelen=txq,
        ctrlmode=ctrlmode,
    )


def _as_int_hex(text: str | None) -> int | None:
    try:
        return int(text.strip(), 0) if text else None
    except ValueError:
        return None
