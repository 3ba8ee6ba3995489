"""Checks of the CAN side: kernel support, vcan for the tests, each CAN link's setup."""

from __future__ import annotations

from host.checks.can_links import CanInterface
from host.checks.model import FAIL, NA, OK, WARN, Check, HostReader, Options

TXQUEUELEN_MIN = 32
TXQUEUELEN_SUGGESTED = 128


def _rate(b: int | None) -> str:
    if b is None:
        return "?"
    return f"{b / 1e6:g}M" if b >= 1_000_000 else f"{b / 1e3:g}k"


def link_setup_command(name: str, options: Options) -> str:
    """The ``ip link`` commands that configure a CAN channel for this controller."""
    fd = " dbitrate 5000000 fd on" if options.fd else ""
    return (f"sudo ip link set {name} down; sudo ip link set {name} type can bitrate 1000000{fd} "
            f"restart-ms 100; sudo ip link set {name} txqueuelen {TXQUEUELEN_SUGGESTED}; "
            f"sudo ip link set {name} up")


def check_can_kernel(reader: HostReader, options: Options) -> Check:
    name = "CAN kernel support"
    if not options.check_can:
        return Check(name, NA, "not checked (--no-can)")
    if reader.listdir("/proc/net/can") is not None:
        return Check(name, OK, "CAN protocol family loaded (/proc/net/can)")
    for module in ("can", "can_raw"):
        result = reader.run(["modinfo", module])
        if result is not None and result.returncode == 0:
            return Check(name, WARN, f"module '{module}' available but not loaded",
                         "`sudo modprobe can can_raw` (persist: add them to /etc/modules-load.d/can.conf)")
    return Check(name, FAIL, "no CAN support: /proc/net/can absent and no loadable can module "
                             "(kernel built without CONFIG_CAN)",
                 "use a kernel with CONFIG_CAN, CONFIG_CAN_RAW and the driver of your CAN adapter "
                 "(distribution kernels ship them as modules)")


def check_vcan(reader: HostReader, options: Options, interfaces: list[CanInterface]) -> Check:
    name = "vcan (tests)"
    if not options.check_can:
        return Check(name, NA, "not checked (--no-can)")
    present = [i.name for i in interfaces if i.kind == "vcan"]
    if present:
        return Check(name, OK, f"vcan interfaces: {', '.join(present)}")
    if reader.listdir("/sys/module/vcan") is not None:
        return Check(name, OK, "vcan module loaded, no vcan interface",
                     "`sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 up` for the vcan tests")
    result = reader.run(["modinfo", "vcan"])
    if result is not None and result.returncode == 0:
        return Check(name, WARN, "vcan module available, not loaded: the tests marked vcan are skipped",
                     "`sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 up`")
    return Check(name, WARN, "no vcan module: the tests marked vcan are skipped (only the tests need it)",
                 "install the kernel's extra modules (e.g. `linux-modules-extra-$(uname -r)`), then "
                 "`sudo modprobe vcan`")


def check_can_interfaces(reader: HostReader, options: Options, interfaces: list[CanInterface]) -> list[Check]:
    name = "CAN interfaces"
    if not options.check_can:
        return [Check(name, NA, "not checked (--no-can)")]
    checks = []
    real = [i for i in interfaces if not i.virtual]
    if not interfaces:
        checks.append(Check(name, FAIL, "no CAN interface (no /sys/class/net/*/type == 280)",
                            "connect the CAN adapter, load its driver (`dmesg | grep -i can`), then "
                            + link_setup_command(options.channels[0] if options.channels else "can0", options)))
    else:
        listed = ", ".join(f"{i.name} ({i.kind or 'can'}, {'up' if i.up else 'down'})" for i in interfaces)
        status = OK if real or options.channels else WARN
        checks.append(Check(name, status, listed,
                            "" if status == OK else "only virtual CAN interfaces: no real bus attached"))
    by_name = {i.name: i for i in interfaces}
    for wanted in options.channels:
        if wanted not in by_name:
            checks.append(Check(f"CAN {wanted}", FAIL, f"{wanted}: no such CAN interface",
                                "check the adapter and its name (`ip -details link show type can`)"))
    for iface in interfaces:
        if options.channels and iface.name not in options.channels:
            continue
        checks.append(_check_interface(iface, options))
    return checks


def _check_interface(iface: CanInterface, options: Options) -> Check:
    name = f"CAN {iface.name}"
    setup = link_setup_command(iface.name, options)
    if iface.virtual:
        state = "up" if iface.up else "down"
        status = OK if iface.up else WARN
        return Check(name, status, f"virtual ({iface.kind}), {state}: no bit timing, fine for tests, not a real bus",
                     "" if iface.up else f"`sudo ip link set {iface.name} up`")
    parts = [
        "up" if iface.up else "down",
        f"state {iface.state or '?'}",
        f"bitrate {_rate(iface.bitrate)}" + (f"/{_rate(iface.data_bitrate)}" if iface.fd else ""),
        "FD on" if iface.fd else "FD off",
        f"restart-ms {iface.restart_ms if iface.restart_ms is not None else '?'}",
        f"txqueuelen {iface.txqueuelen if iface.txqueuelen is not None else '?'}",
    ]
    found = ", ".join(parts)
    if not iface.up:
        return Check(name, FAIL, found, setup)
    if iface.state in ("BUS-OFF", "STOPPED"):
        return Check(name, FAIL, found + ": the controller is off the bus",
                     "check wiring, 120 ohm termination at both ends and that every node uses the same "
                     f"bit rate; then `sudo ip link set {iface.name} type can restart` (or set restart-ms)")
    if options.fd and not iface.fd:
        return Check(name, FAIL, found + ": CAN FD is required but off", setup)
    problems, fixes = [], []
    if iface.state in ("ERROR-WARNING", "ERROR-PASSIVE"):
        problems.append(f"{iface.state}: frames are being lost or not acknowledged")
        fixes.append("check termination, wiring and bit rate; `ip -details -statistics link show "
                     f"{iface.name}` shows the error counters")
    if iface.restart_ms == 0:
        problems.append("restart-ms 0: after a bus-off the interface stays down until restarted by hand")
        fixes.append(f"`sudo ip link set {iface.name} type can restart-ms 100` (with the link down)")
    if iface.txqueuelen is not None and iface.txqueuelen < TXQUEUELEN_MIN:
        problems.append(f"txqueuelen {iface.txqueuelen}: bursts (SDO configuration at start-up) get ENOBUFS")
        fixes.append(f"`sudo ip link set {iface.name} txqueuelen {TXQUEUELEN_SUGGESTED}`")
    if problems:
        return Check(name, WARN, found + "; " + "; ".join(problems), "; ".join(fixes))
    return Check(name, OK, found)
