"""The CPUs the loop runs on: isolation, tickless operation, count, governor, SMT."""

from __future__ import annotations

import re
from collections.abc import Iterable

from host.checks.model import FAIL, NA, OK, WARN, Check, HostReader, Options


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


def _last_cpu(reader: HostReader) -> int:
    n = reader.cpu_count() or 1
    return max(n - 1, 0)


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
