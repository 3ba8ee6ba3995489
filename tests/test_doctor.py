"""`edcal doctor` on this machine."""

from __future__ import annotations

import json

from edcal.cli import main
from host.checks import STATUSES



def test_doctor_json_on_this_machine(capsys):
    code = main(["doctor", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == (0 if doc["ready"] else 1)
    names = [c["name"] for c in doc["checks"]]
    for expected in ("kernel preemption", "RLIMIT_RTPRIO", "RLIMIT_MEMLOCK", "SCHED_FIFO", "mlockall",
                     "RT throttling", "isolated CPUs", "CPU frequency governor", "CAN kernel support",
                     "CAN interfaces"):
        assert expected in names
    assert all(c["status"] in STATUSES for c in doc["checks"])
    assert sum(doc["summary"].values()) == len(doc["checks"])


def test_doctor_table_on_this_machine(capsys):
    code = main(["doctor"])
    out = capsys.readouterr().out
    assert code in (0, 1)
    assert "kernel preemption" in out and ("not ready" in out or "ready" in out)


def test_doctor_bad_input(capsys):
    assert main(["doctor", "--rt-priority", "0"]) == 2
    assert "1..99" in capsys.readouterr().err
    assert main(["doctor", "--no-can", "--channel", "can0"]) == 2
