"""Is this host ready to hold a 10 kHz control loop over SocketCAN, and what to change.

Every check is a pure function of what a :class:`HostReader` returns (file contents,
directory listings, command output, resource limits, the outcome of a trial), so tests
inject a fake host and the live host is read only by :class:`SystemReader`, the
imperative shell. A check yields a :class:`Check`: its name, a status

- ``ok``: as a real-time deployment wants it,
- ``warn``: works, but costs latency or robustness; the fix says what to change,
- ``fail``: the controller cannot run on real drives from this host as it is,
- ``n/a``: the host does not have the feature (no cpufreq, no SMT, ...),

what was found, and the fix as commands. The host is *ready* when no check fails.

Background (DESIGN section 5): on a stock kernel a busy loop pinned to a core loses
about 3 % of its time to stalls; SCHED_FIFO with the kernel's RT throttling
(sched_rt_runtime_us = 950000) stops a busy-polling loop 50 ms every second, which is
worse than not using it. Isolated CPUs, nohz_full, the performance governor and a
PREEMPT_RT kernel are what remove the stalls on a real target.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Protocol

OK, WARN, FAIL, NA = "ok", "warn", "fail", "n/a"
STATUSES = (OK, WARN, FAIL, NA)
UNLIMITED = -1  # RLIM_INFINITY as the reader reports it

# Linux capability numbers (include/uapi/linux/capability.h)
CAP_NET_ADMIN = 12
CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23

ARPHRD_CAN = 280  # /sys/class/net/*/type of a CAN interface (include/uapi/linux/if_arp.h)
DEFAULT_RT_PRIORITY = 80
MEMLOCK_WANTED = 512 * 1024 * 1024  # the controller maps a few hundred MiB (numpy, numba)
TXQUEUELEN_MIN = 32
TXQUEUELEN_SUGGESTED = 128


@dataclass(frozen=True)
class Check:
    """One finding: ``status`` is one of ``ok``, ``warn``, ``fail``, ``n/a``."""

    name: str
    status: str
    found: str
    fix: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"{self.name}: status {self.status!r} is not one of {STATUSES}")


@dataclass(frozen=True)
class HostReport:
    checks: tuple[Check, ...]

    @property
    def ready(self) -> bool:
        return not any(c.status == FAIL for c in self.checks)

    def count(self, status: str) -> int:
        return sum(1 for c in self.checks if c.status == status)

    def to_dict(self) -> dict:
        return {
            "ready": self.ready,
            "summary": {s: self.count(s) for s in STATUSES},
            "checks": [asdict(c) for c in self.checks],
        }


@dataclass(frozen=True)
class CommandResult:
    returncode: int
    stdout: str
    stderr: str = ""


@dataclass(frozen=True)
class Trial:
    """The outcome of trying something on a throwaway process."""

    ok: bool
    detail: str


class HostReader(Protocol):
    """What the checks read. Every method returns ``None`` when the thing is absent."""

    def read(self, path: str) -> str | None: ...
    def listdir(self, path: str) -> list[str] | None: ...
    def run(self, argv: Sequence[str]) -> CommandResult | None: ...
    def uname_version(self) -> str: ...
    def uname_release(self) -> str: ...
    def rlimit(self, name: str) -> tuple[int, int] | None: ...
    def cpu_count(self) -> int | None: ...
    def affinity(self) -> set[int] | None: ...
    def try_sched_fifo(self, priority: int) -> Trial: ...
    def try_mlockall(self) -> Trial: ...


@dataclass(frozen=True)
class Options:
    """What the deployment expects of the host."""

    rt_priority: int = DEFAULT_RT_PRIORITY
    channels: tuple[str, ...] = ()  # CAN interfaces that must exist, up, and well configured
    fd: bool = False  # the channels must have CAN FD on
    check_can: bool = True  # False judges a host for emulator-only use (CAN checks n/a)


# ---------------------------------------------------------------- parsing helpers


def parse_cpu_list(text: str | None) -> list[int]:
    """``"0-2,5"`` -> ``[0, 1, 2, 5]`` (the kernel's cpulist format); ``(null)`` -> []."""
    if text is None:
        return []
    text = text.strip()
    if not text or text == "(null)":
        return []
    cpus: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            cpus.extend(range(int(lo), int(hi.split(":")[0]) + 1))
        else:
            cpus.append(int(part))
    return sorted(set(cpus))


def format_cpu_list(cpus: Iterable[int]) -> str:
    """The inverse of :func:`parse_cpu_list`: ``[0, 1, 2, 5]`` -> ``"0-2,5"``."""
    cpus = sorted(set(cpus))
    out, i = [], 0
    while i < len(cpus):
        j = i
        while j + 1 < len(cpus) and cpus[j + 1] == cpus[j] + 1:
            j += 1
        out.append(str(cpus[i]) if i == j else f"{cpus[i]}-{cpus[j]}")
        i = j + 1
    return ",".join(out)


def effective_capabilities(status_text: str | None) -> int | None:
    """The CapEff bit mask from /proc/self/status, or None when unreadable."""
    if not status_text:
        return None
    m = re.search(r"^CapEff:\s*([0-9a-fA-F]+)\s*$", status_text, re.MULTILINE)
    return int(m.group(1), 16) if m else None


def has_capability(reader: HostReader, cap: int) -> bool:
    caps = effective_capabilities(reader.read("/proc/self/status"))
    return caps is not None and bool(caps >> cap & 1)


def _limit_text(value: int) -> str:
    return "unlimited" if value == UNLIMITED else str(value)


def _bytes_text(value: int) -> str:
    if value == UNLIMITED:
        return "unlimited"
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if value >= size:
            return f"{value / size:g} {unit}"
    return f"{value} B"


def _last_cpu(reader: HostReader) -> int:
    n = reader.cpu_count() or 1
    return max(n - 1, 0)


# ---------------------------------------------------------------- checks: kernel and scheduling


def check_preemption(reader: HostReader, options: Options) -> Check:
    name = "kernel preemption"
    version = reader.uname_version() or ""
    release = reader.uname_release() or ""
    realtime = (reader.read("/sys/kernel/realtime") or "").strip()
    rt_fix = (
        "install a PREEMPT_RT kernel: Debian `sudo apt install linux-image-rt-amd64`, "
        "Ubuntu `sudo pro enable realtime-kernel`, or build with CONFIG_PREEMPT_RT=y"
    )
    if realtime == "1" or "PREEMPT_RT" in version:
        return Check(name, OK, f"PREEMPT_RT kernel {release} ({version.strip()})")
    if "PREEMPT_DYNAMIC" in version:
        mode = _dynamic_preempt_mode(reader)
        if mode is None:
            return Check(
                name, WARN,
                f"{release}: PREEMPT_DYNAMIC, not PREEMPT_RT; current model unknown "
                "(/sys/kernel/debug/sched/preempt not readable, no preempt= on the command line)",
                f"{rt_fix}; on this kernel at least boot with `preempt=full` "
                "(check: sudo cat /sys/kernel/debug/sched/preempt)",
            )
        if mode in ("full", "lazy"):
            return Check(name, WARN, f"{release}: PREEMPT_DYNAMIC, model '{mode}', not PREEMPT_RT", rt_fix)
        return Check(
            name, FAIL,
            f"{release}: PREEMPT_DYNAMIC, model '{mode}': kernel code is not preempted, "
            "millisecond latencies are normal",
            f"boot with `preempt=full` (GRUB_CMDLINE_LINUX in /etc/default/grub, then "
            f"`sudo update-grub`), better: {rt_fix}",
        )
    if re.search(r"\bPREEMPT\b", version):
        return Check(name, WARN, f"{release}: fully preemptible (CONFIG_PREEMPT), not PREEMPT_RT", rt_fix)
    return Check(
        name, FAIL,
        f"{release}: no kernel preemption (voluntary or none): millisecond latencies are normal",
        rt_fix,
    )


def _dynamic_preempt_mode(reader: HostReader) -> str | None:
    text = reader.read("/sys/kernel/debug/sched/preempt")
    if text:
        m = re.search(r"\((\w+)\)", text)  # "none voluntary (full) lazy"
        if m:
            return m.group(1)
    cmdline = reader.read("/proc/cmdline") or ""
    m = re.search(r"(?:^|\s)preempt=(\w+)", cmdline)
    return m.group(1) if m else None


def check_rtprio_limit(reader: HostReader, options: Options) -> Check:
    name = "RLIMIT_RTPRIO"
    limits = reader.rlimit("RTPRIO")
    fix = (
        f"add `@edcal - rtprio {options.rt_priority + 10}` to /etc/security/limits.d/99-edcal.conf "
        f"(log in again), or `LimitRTPRIO={options.rt_priority + 10}` in the systemd unit"
    )
    if limits is None:
        return Check(name, NA, "resource limits not readable on this platform")
    soft, hard = limits
    found = f"soft {_limit_text(soft)}, hard {_limit_text(hard)}"
    if has_capability(reader, CAP_SYS_NICE):
        return Check(name, OK, f"{found}; CAP_SYS_NICE held, so any priority is allowed")

    def enough(v: int) -> bool:
        return v == UNLIMITED or v >= options.rt_priority

    if enough(soft):
        return Check(name, OK, f"{found}: SCHED_FIFO priority {options.rt_priority} allowed")
    if enough(hard):
        return Check(name, WARN, f"{found}: the soft limit is below priority {options.rt_priority}",
                     f"`ulimit -r {options.rt_priority}` in the starting shell, or {fix}")
    return Check(name, WARN, f"{found}: real-time priority {options.rt_priority} not allowed", fix)


def check_memlock_limit(reader: HostReader, options: Options) -> Check:
    name = "RLIMIT_MEMLOCK"
    limits = reader.rlimit("MEMLOCK")
    fix = ("add `@edcal - memlock unlimited` to /etc/security/limits.d/99-edcal.conf, "
           "or `LimitMEMLOCK=infinity` in the systemd unit")
    if limits is None:
        return Check(name, NA, "resource limits not readable on this platform")
    soft, hard = limits
    found = f"soft {_bytes_text(soft)}, hard {_bytes_text(hard)}"
    if has_capability(reader, CAP_IPC_LOCK):
        return Check(name, OK, f"{found}; CAP_IPC_LOCK held, so the limit does not apply")
    if soft == UNLIMITED or soft >= MEMLOCK_WANTED:
        return Check(name, OK, found)
    return Check(
        name, WARN,
        f"{found}: mlockall(MCL_CURRENT) fails once the process maps more than the limit, and the "
        f"controller maps a few hundred MiB; unlocked pages can fault in the loop",
        fix,
    )


def check_mlockall(reader: HostReader, options: Options) -> Check:
    name = "mlockall"
    trial = reader.try_mlockall()
    if trial.ok:
        return Check(name, OK, "mlockall(MCL_CURRENT | MCL_FUTURE) works on a throwaway process"
                               + (f" ({trial.detail})" if trial.detail else ""))
    return Check(name, WARN, f"mlockall failed on a throwaway process: {trial.detail}",
                 "raise RLIMIT_MEMLOCK (see above) or grant CAP_IPC_LOCK "
                 "(`AmbientCapabilities=CAP_IPC_LOCK` in the systemd unit)")


def check_sched_fifo(reader: HostReader, options: Options) -> Check:
    name = "SCHED_FIFO"
    trial = reader.try_sched_fifo(options.rt_priority)
    if trial.ok:
        detail = f" ({trial.detail})" if trial.detail else ""
        return Check(name, OK, f"SCHED_FIFO priority {options.rt_priority} granted to a throwaway "
                               f"process{detail}; see RT throttling before using it on a busy loop")
    return Check(name, WARN, f"SCHED_FIFO priority {options.rt_priority} refused: {trial.detail}",
                 "raise RLIMIT_RTPRIO (see above) or grant CAP_SYS_NICE "
                 "(`AmbientCapabilities=CAP_SYS_NICE` in the systemd unit); in a container, "
                 "also `--cap-add SYS_NICE` and an RT cgroup budget")


def check_rt_throttling(reader: HostReader, options: Options) -> Check:
    name = "RT throttling"
    runtime = reader.read("/proc/sys/kernel/sched_rt_runtime_us")
    period = reader.read("/proc/sys/kernel/sched_rt_period_us")
    if runtime is None:
        return Check(name, NA, "/proc/sys/kernel/sched_rt_runtime_us not present")
    try:
        runtime_us = int(runtime.strip())
        period_us = int(period.strip()) if period else 1_000_000
    except ValueError:
        return Check(name, WARN, f"unexpected sched_rt_runtime_us {runtime.strip()!r}")
    if runtime_us < 0:
        return Check(name, OK, "off (sched_rt_runtime_us = -1): a SCHED_FIFO loop is never throttled; "
                               "keep it on an isolated CPU so it cannot starve the rest")
    stop_ms = (period_us - runtime_us) / 1000.0
    return Check(
        name, WARN,
        f"sched_rt_runtime_us = {runtime_us} per {period_us} us: a busy-polling SCHED_FIFO loop is "
        f"stopped about {stop_ms:g} ms every {period_us / 1e6:g} s, worse than not using SCHED_FIFO",
        "either keep the loop SCHED_OTHER (or block between cycles), or give it an isolated CPU and "
        "`sudo sysctl -w kernel.sched_rt_runtime_us=-1` (persist in /etc/sysctl.d/99-edcal.conf)",
    )


# ---------------------------------------------------------------- checks: CPUs


def check_isolated_cpus(reader: HostReader, options: Options) -> Check:
    name = "isolated CPUs"
    text = reader.read("/sys/devices/system/cpu/isolated")
    if text is None:
        return Check(name, NA, "/sys/devices/system/cpu/isolated not present")
    cpus = parse_cpu_list(text)
    last = _last_cpu(reader)
    if cpus:
        return Check(name, OK, f"isolated: {format_cpu_list(cpus)}; pin the loop there "
                               f"(`taskset -c {cpus[-1]}` or CPUAffinity={cpus[-1]})")
    return Check(
        name, WARN, "none: the scheduler, interrupts and timers share every CPU with the loop",
        f"add `isolcpus=domain,managed_irq,{last} nohz_full={last} rcu_nocbs={last}` to "
        "GRUB_CMDLINE_LINUX in /etc/default/grub, `sudo update-grub`, reboot",
    )


def check_nohz_full(reader: HostReader, options: Options) -> Check:
    name = "nohz_full"
    text = reader.read("/sys/devices/system/cpu/nohz_full")
    last = _last_cpu(reader)
    if text is None:
        return Check(name, NA, "kernel built without CONFIG_NO_HZ_FULL (/sys/devices/system/cpu/nohz_full absent)")
    cpus = parse_cpu_list(text)
    if cpus:
        return Check(name, OK, f"tickless CPUs: {format_cpu_list(cpus)}")
    return Check(name, WARN, "no tickless CPU: the scheduler tick interrupts the loop every 1-4 ms",
                 f"boot with `nohz_full={last} rcu_nocbs={last}` (with isolcpus on the same CPU)")


def check_cpus(reader: HostReader, options: Options) -> Check:
    name = "CPU count and affinity"
    n = reader.cpu_count()
    affinity = reader.affinity()
    isolated = parse_cpu_list(reader.read("/sys/devices/system/cpu/isolated"))
    if n is None:
        return Check(name, WARN, "CPU count unknown")
    found = f"{n} CPUs"
    if affinity is not None:
        found += f", this process may run on {format_cpu_list(affinity)}"
    if n < 2:
        return Check(name, FAIL, found + ": the loop would share its only CPU with everything else",
                     "use a target with at least 2 CPUs (one for the loop, one for the rest)")
    if isolated and affinity is not None and not set(isolated) <= affinity:
        found += (f"; isolated CPUs {format_cpu_list(isolated)} are outside the default affinity, "
                  "as intended: start the loop with taskset or CPUAffinity=")
    if n == 2:
        return Check(name, OK, found + "; with 2 CPUs the loop gets one, the OS and telemetry share the other")
    return Check(name, OK, found)


def check_governor(reader: HostReader, options: Options) -> Check:
    name = "CPU frequency governor"
    entries = reader.listdir("/sys/devices/system/cpu") or []
    cpus = sorted((e for e in entries if re.fullmatch(r"cpu\d+", e)), key=lambda e: int(e[3:]))
    governors: dict[str, str] = {}
    for cpu in cpus:
        text = reader.read(f"/sys/devices/system/cpu/{cpu}/cpufreq/scaling_governor")
        if text is not None:
            governors[cpu] = text.strip()
    if not governors:
        return Check(name, NA, "no cpufreq scaling_governor: fixed clock, or frequency managed by the "
                               "firmware or hypervisor")
    others = {cpu: g for cpu, g in governors.items() if g != "performance"}
    summary = ", ".join(f"{cpu}: {g}" for cpu, g in governors.items())
    if not others:
        return Check(name, OK, f"performance on every CPU ({len(governors)})")
    return Check(name, WARN, f"{summary}: frequency changes add latency to the loop",
                 "`sudo cpupower frequency-set -g performance` (or "
                 "`echo performance | sudo tee /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor`)")


def check_smt(reader: HostReader, options: Options) -> Check:
    name = "SMT (hyper-threading)"
    active = reader.read("/sys/devices/system/cpu/smt/active")
    control = (reader.read("/sys/devices/system/cpu/smt/control") or "").strip()
    if active is None:
        return Check(name, NA, "/sys/devices/system/cpu/smt not present")
    if active.strip() == "1":
        last = _last_cpu(reader)
        siblings = reader.read(f"/sys/devices/system/cpu/cpu{last}/topology/thread_siblings_list")
        sib = f"; cpu{last} shares its core with {siblings.strip()}" if siblings else ""
        return Check(name, WARN, f"active (control: {control or '?'}){sib}: the sibling thread steals "
                                 "execution units and cache from the loop",
                     "isolate both siblings of the loop's core, or "
                     "`echo off | sudo tee /sys/devices/system/cpu/smt/control` (boot: `nosmt`)")
    return Check(name, OK, f"inactive (control: {control or '?'})")


def check_clocksource(reader: HostReader, options: Options) -> Check:
    name = "clocksource"
    text = reader.read("/sys/devices/system/clocksource/clocksource0/current_clocksource")
    if text is None:
        return Check(name, NA, "current_clocksource not present")
    source = text.strip()
    available = (reader.read("/sys/devices/system/clocksource/clocksource0/available_clocksource") or "").split()
    if source in ("hpet", "acpi_pm", "jiffies", "refined-jiffies"):
        fix = ("`echo tsc | sudo tee /sys/devices/system/clocksource/clocksource0/current_clocksource`"
               if "tsc" in available else "check the TSC (dmesg | grep -i tsc): it was marked unstable")
        return Check(name, WARN, f"{source}: clock reads are not served by the vDSO and cost "
                                 "microseconds each", fix)
    return Check(name, OK, source)


# ---------------------------------------------------------------- checks: CAN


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


# ---------------------------------------------------------------- the report


HOST_CHECKS: tuple[Callable[[HostReader, Options], Check], ...] = (
    check_preemption,
    check_rtprio_limit,
    check_memlock_limit,
    check_mlockall,
    check_sched_fifo,
    check_rt_throttling,
    check_isolated_cpus,
    check_nohz_full,
    check_cpus,
    check_governor,
    check_smt,
    check_clocksource,
    check_can_kernel,
)


def run_checks(reader: HostReader, options: Options = Options()) -> HostReport:
    """Every check against ``reader``; a check that raises becomes a ``warn`` saying so."""
    checks: list[Check] = []
    for fn in HOST_CHECKS:
        checks.append(_guarded(fn.__name__, lambda fn=fn: [fn(reader, options)]))
    try:
        interfaces = can_interfaces(reader) if options.check_can else []
    except Exception as exc:  # the shell reports, it never crashes on an odd host
        interfaces = []
        checks.append(Check("CAN interfaces", WARN, f"could not list CAN interfaces: {exc!r}"))
    checks.append(_guarded("check_vcan", lambda: [check_vcan(reader, options, interfaces)]))
    checks.extend(_guarded_many("check_can_interfaces",
                                lambda: check_can_interfaces(reader, options, interfaces)))
    return HostReport(tuple(checks))


def _guarded(label: str, fn: Callable[[], list[Check]]) -> Check:
    return _guarded_many(label, fn)[0]


def _guarded_many(label: str, fn: Callable[[], list[Check]]) -> list[Check]:
    try:
        return fn()
    except Exception as exc:
        name = label.removeprefix("check_").replace("_", " ")
        return [Check(name, WARN, f"could not check: {exc!r}")]


# ---------------------------------------------------------------- the live host


_FIFO_TRIAL = """
import os, sys
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[1])))
    print("ok", os.sched_getscheduler(0) == os.SCHED_FIFO)
except OSError as e:
    print("error", e.errno, e.strerror)
"""

_MLOCK_TRIAL = """
import ctypes, os
libc = ctypes.CDLL(None, use_errno=True)
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)
if rc != 0 and ctypes.get_errno() == 22:  # EINVAL: kernel before 4.4 has no MCL_ONFAULT
    rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
if rc == 0:
    libc.munlockall()
    print("ok")
else:
    e = ctypes.get_errno()
    print("error", e, os.strerror(e))
"""


class SystemReader:
    """The live host. Trials run in a throwaway child process, which then exits."""

    def __init__(self, timeout_s: float = 10.0) -> None:
        self.timeout_s = timeout_s

    def read(self, path: str) -> str | None:
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                return f.read()
        except OSError:
            return None

    def listdir(self, path: str) -> list[str] | None:
        try:
            return sorted(os.listdir(path))
        except OSError:
            return None

    def run(self, argv: Sequence[str]) -> CommandResult | None:
        try:
            p = subprocess.run(list(argv), capture_output=True, text=True, timeout=self.timeout_s, check=False)
        except (OSError, subprocess.SubprocessError):
            return None
        return CommandResult(p.returncode, p.stdout, p.stderr)

    def uname_version(self) -> str:
        return os.uname().version

    def uname_release(self) -> str:
        return os.uname().release

    def rlimit(self, name: str) -> tuple[int, int] | None:
        try:
            import resource
        except ImportError:
            return None
        res = getattr(resource, f"RLIMIT_{name}", None)
        if res is None:
            return None
        soft, hard = resource.getrlimit(res)
        inf = resource.RLIM_INFINITY
        return (UNLIMITED if soft == inf else soft, UNLIMITED if hard == inf else hard)

    def cpu_count(self) -> int | None:
        return os.cpu_count()

    def affinity(self) -> set[int] | None:
        try:
            return set(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            return None

    def _trial(self, code: str, *args: str) -> Trial:
        result = self.run([sys.executable, "-c", code, *args])
        if result is None:
            return Trial(False, "could not start a trial process")
        lines = result.stdout.strip().splitlines() or result.stderr.strip().splitlines()[-1:]
        text = lines[-1] if lines else "no output from the trial process"
        if text.startswith("ok"):
            return Trial(True, "")
        return Trial(False, text.removeprefix("error ").strip())

    def try_sched_fifo(self, priority: int) -> Trial:
        if not hasattr(os, "sched_setscheduler"):
            return Trial(False, "no sched_setscheduler on this platform")
        return self._trial(_FIFO_TRIAL, str(priority))

    def try_mlockall(self) -> Trial:
        return self._trial(_MLOCK_TRIAL)
