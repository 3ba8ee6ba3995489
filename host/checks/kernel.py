"""The kernel under the loop: preemption model, RT throttling, clocksource."""

from __future__ import annotations

import re

from host.checks.model import FAIL, NA, OK, WARN, Check, HostReader, Options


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
