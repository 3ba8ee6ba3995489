"""Host checks: each check against an injected host."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import pytest

from host import checks as hc
from host.checks import FAIL, NA, OK, WARN, CommandResult, Options, Trial

ALL_CAPS = "CapEff:\t000001ffffffffff\n"
NO_CAPS = "CapEff:\t0000000000000000\n"


@dataclass
class FakeHost:
    """A host described by data: files, directories, command outputs, limits, trials."""

    files: dict[str, str] = field(default_factory=dict)
    dirs: dict[str, list[str]] = field(default_factory=dict)
    commands: dict[tuple[str, ...], CommandResult] = field(default_factory=dict)
    version: str = "#1 SMP PREEMPT_DYNAMIC"
    release: str = "6.8.0-test"
    limits: dict[str, tuple[int, int]] = field(default_factory=dict)
    cpus: int | None = 4
    allowed: set[int] | None = None
    fifo: Trial = Trial(True, "")
    mlock: Trial = Trial(True, "")

    def read(self, path):
        return self.files.get(path)

    def listdir(self, path):
        return self.dirs.get(path)

    def run(self, argv):
        return self.commands.get(tuple(argv))

    def uname_version(self):
        return self.version

    def uname_release(self):
        return self.release

    def rlimit(self, name):
        return self.limits.get(name)

    def cpu_count(self):
        return self.cpus

    def affinity(self):
        return self.allowed if self.allowed is not None else (set(range(self.cpus)) if self.cpus else None)

    def try_sched_fifo(self, priority):
        return self.fifo

    def try_mlockall(self):
        return self.mlock


def ready_host() -> FakeHost:
    """A well-prepared RT target with two FD CAN channels."""
    host = FakeHost(
        version="#1 SMP PREEMPT_RT",
        files={
            "/proc/self/status": NO_CAPS,
            "/sys/kernel/realtime": "1\n",
            "/proc/sys/kernel/sched_rt_runtime_us": "-1\n",
            "/proc/sys/kernel/sched_rt_period_us": "1000000\n",
            "/sys/devices/system/cpu/isolated": "3\n",
            "/sys/devices/system/cpu/nohz_full": "3\n",
            "/sys/devices/system/cpu/smt/active": "0\n",
            "/sys/devices/system/cpu/smt/control": "off\n",
            "/sys/devices/system/clocksource/clocksource0/current_clocksource": "tsc\n",
        },
        dirs={"/sys/devices/system/cpu": ["cpu0", "cpu1", "cpu2", "cpu3", "cpufreq", "isolated"],
              "/proc/net/can": ["raw", "stats"], "/sys/module/vcan": []},
        limits={"RTPRIO": (95, 95), "MEMLOCK": (hc.UNLIMITED, hc.UNLIMITED)},
        allowed={0, 1, 2},
    )
    for i in range(4):
        host.files[f"/sys/devices/system/cpu/cpu{i}/cpufreq/scaling_governor"] = "performance\n"
    add_can(host, "can0")
    add_can(host, "can1")
    return host


def can_link(name, *, up=True, state="ERROR-ACTIVE", fd=True, restart_ms=100, txqlen=128, kind="can"):
    info = {"ctrlmode": ["FD"] if fd else [], "state": state, "restart_ms": restart_ms,
            "bittiming": {"bitrate": 1_000_000, "sample_point": "0.800"}}
    if fd:
        info["data_bittiming"] = {"bitrate": 5_000_000, "sample_point": "0.750"}
    link = {"ifname": name, "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"] if up else ["NOARP", "ECHO"],
            "operstate": "UP" if up else "DOWN", "txqlen": txqlen, "link_type": "can",
            "linkinfo": {"info_kind": kind, "info_data": info if kind == "can" else {}}}
    return link


def add_can(host: FakeHost, name: str, **kw) -> None:
    host.dirs.setdefault("/sys/class/net", ["eth0", "lo"]).append(name)
    host.files[f"/sys/class/net/{name}/type"] = "280\n"
    host.files.setdefault("/sys/class/net/eth0/type", "1\n")
    key = ("ip", "-details", "-json", "link", "show")
    links = json.loads(host.commands[key].stdout) if key in host.commands else []
    links.append(can_link(name, **kw))
    host.commands[key] = CommandResult(0, json.dumps(links))


def by_name(report):
    return {c.name: c for c in report.checks}


# ---------------------------------------------------------------- whole report


def test_prepared_target_is_ready():
    report = hc.run_checks(ready_host(), Options(channels=("can0", "can1"), fd=True))
    bad = [c for c in report.checks if c.status in (WARN, FAIL)]
    assert report.ready and not bad, bad
    assert report.to_dict()["ready"] is True


def test_host_without_can_is_not_ready():
    host = ready_host()
    host.dirs.pop("/proc/net/can")
    host.dirs["/sys/class/net"] = ["eth0", "lo"]
    host.commands.clear()
    report = hc.run_checks(host)
    checks = by_name(report)
    assert checks["CAN kernel support"].status == FAIL
    assert checks["CAN interfaces"].status == FAIL
    assert "ip link set can0" in checks["CAN interfaces"].fix
    assert not report.ready
    assert hc.run_checks(host, Options(check_can=False)).ready  # emulator-only use


def test_a_crashing_check_becomes_a_warning():
    class Broken(FakeHost):
        def rlimit(self, name):
            raise RuntimeError("boom")

    report = hc.run_checks(Broken())
    assert by_name(report)["rtprio limit"].status == WARN
    assert "boom" in by_name(report)["rtprio limit"].found


def test_empty_host_does_not_crash():
    host = FakeHost(version="", release="", cpus=None)
    report = hc.run_checks(host)
    assert all(c.status in hc.STATUSES for c in report.checks)
    assert by_name(report)["CPU frequency governor"].status == NA


# ---------------------------------------------------------------- kernel


@pytest.mark.parametrize("version, files, status, word", [
    ("#1 SMP PREEMPT_RT Thu", {}, OK, "PREEMPT_RT"),
    ("#1 SMP PREEMPT_DYNAMIC", {"/sys/kernel/realtime": "1\n"}, OK, "PREEMPT_RT"),
    ("#1 SMP PREEMPT_DYNAMIC", {"/sys/kernel/debug/sched/preempt": "none voluntary (full) lazy\n"}, WARN, "full"),
    ("#1 SMP PREEMPT_DYNAMIC", {"/sys/kernel/debug/sched/preempt": "(none) voluntary full\n"}, FAIL, "none"),
    ("#1 SMP PREEMPT_DYNAMIC", {"/proc/cmdline": "quiet preempt=voluntary\n"}, FAIL, "voluntary"),
    ("#1 SMP PREEMPT_DYNAMIC", {}, WARN, "unknown"),
    ("#1 SMP PREEMPT Mon Jan 1", {}, WARN, "CONFIG_PREEMPT"),
    ("#1 SMP Mon Jan 1", {}, FAIL, "no kernel preemption"),
])
def test_preemption(version, files, status, word):
    check = hc.check_preemption(FakeHost(version=version, files=files), Options())
    assert check.status == status
    assert word in check.found
    if status != OK:
        assert "PREEMPT_RT" in check.fix or "preempt=full" in check.fix


def test_rtprio_limit():
    opts = Options(rt_priority=80)
    low = FakeHost(files={"/proc/self/status": NO_CAPS}, limits={"RTPRIO": (0, 0)})
    check = hc.check_rtprio_limit(low, opts)
    assert check.status == WARN and "rtprio" in check.fix and "LimitRTPRIO" in check.fix
    soft_only = FakeHost(files={"/proc/self/status": NO_CAPS}, limits={"RTPRIO": (0, 99)})
    assert "ulimit -r 80" in hc.check_rtprio_limit(soft_only, opts).fix
    enough = FakeHost(files={"/proc/self/status": NO_CAPS}, limits={"RTPRIO": (90, 90)})
    assert hc.check_rtprio_limit(enough, opts).status == OK
    capable = FakeHost(files={"/proc/self/status": ALL_CAPS}, limits={"RTPRIO": (0, 0)})
    assert hc.check_rtprio_limit(capable, opts).status == OK
    assert hc.check_rtprio_limit(FakeHost(), opts).status == NA


def test_memlock_limit():
    small = FakeHost(files={"/proc/self/status": NO_CAPS}, limits={"MEMLOCK": (65536, 65536)})
    check = hc.check_memlock_limit(small, Options())
    assert check.status == WARN and "64 KiB" in check.found and "memlock unlimited" in check.fix
    unlimited = FakeHost(files={"/proc/self/status": NO_CAPS},
                         limits={"MEMLOCK": (hc.UNLIMITED, hc.UNLIMITED)})
    assert hc.check_memlock_limit(unlimited, Options()).status == OK
    capable = FakeHost(files={"/proc/self/status": ALL_CAPS}, limits={"MEMLOCK": (65536, 65536)})
    assert hc.check_memlock_limit(capable, Options()).status == OK


def test_trials():
    refused = FakeHost(fifo=Trial(False, "1 Operation not permitted"), mlock=Trial(False, "12 Cannot allocate"))
    fifo = hc.check_sched_fifo(refused, Options())
    assert fifo.status == WARN and "not permitted" in fifo.found and "CAP_SYS_NICE" in fifo.fix
    mlock = hc.check_mlockall(refused, Options())
    assert mlock.status == WARN and "CAP_IPC_LOCK" in mlock.fix
    assert hc.check_sched_fifo(FakeHost(), Options()).status == OK


def test_rt_throttling():
    throttled = FakeHost(files={"/proc/sys/kernel/sched_rt_runtime_us": "950000\n",
                                "/proc/sys/kernel/sched_rt_period_us": "1000000\n"})
    check = hc.check_rt_throttling(throttled, Options())
    assert check.status == WARN and "50 ms" in check.found and "sched_rt_runtime_us=-1" in check.fix
    off = FakeHost(files={"/proc/sys/kernel/sched_rt_runtime_us": "-1\n"})
    assert hc.check_rt_throttling(off, Options()).status == OK
    assert hc.check_rt_throttling(FakeHost(), Options()).status == NA


# ---------------------------------------------------------------- CPUs


def test_isolated_cpus_and_nohz_full():
    iso = FakeHost(files={"/sys/devices/system/cpu/isolated": "2-3\n",
                          "/sys/devices/system/cpu/nohz_full": "2-3\n"})
    check = hc.check_isolated_cpus(iso, Options())
    assert check.status == OK and "2-3" in check.found and "taskset -c 3" in check.found
    assert hc.check_nohz_full(iso, Options()).status == OK
    none = FakeHost(cpus=4, files={"/sys/devices/system/cpu/isolated": "\n",
                                   "/sys/devices/system/cpu/nohz_full": "(null)\n"})
    check = hc.check_isolated_cpus(none, Options())
    assert check.status == WARN and "isolcpus=domain,managed_irq,3" in check.fix
    assert hc.check_nohz_full(none, Options()).status == WARN
    absent = FakeHost()
    assert hc.check_isolated_cpus(absent, Options()).status == NA
    assert hc.check_nohz_full(absent, Options()).status == NA


def test_cpu_count():
    assert hc.check_cpus(FakeHost(cpus=1), Options()).status == FAIL
    check = hc.check_cpus(FakeHost(cpus=4, allowed={0, 1, 2},
                                   files={"/sys/devices/system/cpu/isolated": "3\n"}), Options())
    assert check.status == OK and "outside the default affinity" in check.found


def test_governor():
    host = FakeHost(dirs={"/sys/devices/system/cpu": ["cpu0", "cpu1", "cpufreq", "online"]},
                    files={"/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor": "powersave\n",
                           "/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor": "performance\n"})
    check = hc.check_governor(host, Options())
    assert check.status == WARN and "cpu0: powersave" in check.found and "cpupower" in check.fix
    host.files["/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor"] = "performance\n"
    assert hc.check_governor(host, Options()).status == OK
    no_cpufreq = FakeHost(dirs={"/sys/devices/system/cpu": ["cpu0", "cpu1"]})
    assert hc.check_governor(no_cpufreq, Options()).status == NA


def test_smt_and_clocksource():
    smt = FakeHost(cpus=4, files={"/sys/devices/system/cpu/smt/active": "1\n",
                                  "/sys/devices/system/cpu/smt/control": "on\n",
                                  "/sys/devices/system/cpu/cpu3/topology/thread_siblings_list": "1,3\n"})
    check = hc.check_smt(smt, Options())
    assert check.status == WARN and "1,3" in check.found
    assert hc.check_smt(FakeHost(), Options()).status == NA
    hpet = FakeHost(files={
        "/sys/devices/system/clocksource/clocksource0/current_clocksource": "hpet\n",
        "/sys/devices/system/clocksource/clocksource0/available_clocksource": "tsc hpet acpi_pm\n"})
    check = hc.check_clocksource(hpet, Options())
    assert check.status == WARN and "echo tsc" in check.fix


# ---------------------------------------------------------------- CAN


def test_can_kernel_support():
    assert hc.check_can_kernel(FakeHost(dirs={"/proc/net/can": []}), Options()).status == OK
    module = FakeHost(commands={("modinfo", "can"): CommandResult(0, "filename: can.ko")})
    check = hc.check_can_kernel(module, Options())
    assert check.status == WARN and "modprobe can" in check.fix
    assert hc.check_can_kernel(FakeHost(), Options()).status == FAIL


def test_can_interface_parsed_from_sysfs_and_ip():
    host = ready_host()
    (can0, can1) = hc.can_interfaces(host)
    assert can0.name == "can0" and can0.up and can0.fd
    assert (can0.bitrate, can0.data_bitrate, can0.restart_ms, can0.txqueuelen) == (1_000_000, 5_000_000, 100, 128)
    assert can0.state == "ERROR-ACTIVE" and not can0.virtual


def test_can_interface_without_ip_json_falls_back_to_sysfs():
    host = FakeHost(dirs={"/sys/class/net": ["can0", "eth0"]},
                    files={"/sys/class/net/can0/type": "280\n", "/sys/class/net/eth0/type": "1\n",
                           "/sys/class/net/can0/flags": "0x40081\n",
                           "/sys/class/net/can0/tx_queue_len": "10\n",
                           "/sys/class/net/can0/operstate": "up\n"})
    (can0,) = hc.can_interfaces(host)
    assert can0.up and can0.txqueuelen == 10 and can0.bitrate is None


@pytest.mark.parametrize("kw, opts, status, text", [
    ({}, Options(fd=True), OK, "bitrate 1M/5M"),
    ({"up": False}, Options(), FAIL, "ip link set can0 up"),
    ({"state": "BUS-OFF"}, Options(), FAIL, "termination"),
    ({"state": "ERROR-PASSIVE"}, Options(), WARN, "error counters"),
    ({"restart_ms": 0}, Options(), WARN, "restart-ms 100"),
    ({"txqlen": 10}, Options(), WARN, "txqueuelen 128"),
    ({"fd": False}, Options(fd=True), FAIL, "fd on"),
])
def test_can_interface_states(kw, opts, status, text):
    host = FakeHost()
    add_can(host, "can0", **kw)
    checks = by_name(hc.run_checks(host, opts))
    check = checks["CAN can0"]
    assert check.status == status
    assert text in check.found + check.fix


def test_requested_channel_missing():
    host = ready_host()
    checks = by_name(hc.run_checks(host, Options(channels=("can0", "can7"))))
    assert checks["CAN can7"].status == FAIL
    assert checks["CAN can0"].status == OK
    assert "CAN can1" not in checks  # only the requested channels are judged


def test_vcan_only():
    host = FakeHost(dirs={"/proc/net/can": []})
    add_can(host, "vcan0", kind="vcan")
    checks = by_name(hc.run_checks(host))
    assert checks["vcan (tests)"].status == OK
    assert checks["CAN interfaces"].status == WARN  # no real bus attached
    assert checks["CAN vcan0"].status == OK and "virtual" in checks["CAN vcan0"].found
    missing = hc.check_vcan(FakeHost(), Options(), [])
    assert missing.status == WARN and "skipped" in missing.found


def test_cpu_list_format():
    assert hc.parse_cpu_list("0-2,5\n") == [0, 1, 2, 5]
    assert hc.parse_cpu_list("(null)") == []
    assert hc.parse_cpu_list(None) == []
    assert hc.format_cpu_list([5, 0, 1, 2]) == "0-2,5"
