"""The robot view as a person sees it: headless Chromium screenshots Rerun's web viewer
(loopback only) and the legs' colours are on it. Skipped, with the reason, where Chromium,
its driver or selenium is not installed (none of them is a dependency of the project)."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys

import pytest

_MISSING = [name for name, present in (
    ("chromium", shutil.which("chromium") or shutil.which("chromium-browser")),
    ("chromium-driver", shutil.which("chromedriver") or shutil.which("chromium-driver")),
    ("selenium", importlib.util.find_spec("selenium")),
) if not present]


@pytest.mark.skipif(bool(_MISSING), reason=f"not installed: {', '.join(_MISSING)} "
                                           "(apt-get install chromium chromium-driver; pip install selenium)")
def test_the_web_viewer_draws_the_mechanism(tmp_path):
    shot = tmp_path / "mechanism.png"
    out = subprocess.run([sys.executable, "-m", "tools.mechanism_screenshot", "--out", str(shot), "--timeout", "120"],
                         capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout + out.stderr
    assert shot.stat().st_size > 10_000 and "mechanism drawn" in out.stdout


def test_without_chromium_the_script_says_what_to_install(tmp_path, monkeypatch, capsys):
    from tools import mechanism_screenshot as shot

    monkeypatch.setattr(shot.shutil, "which", lambda _name: None)
    assert shot.main(["--rrd", str(tmp_path / "none.rrd")]) == 2
    assert "no such recording" in capsys.readouterr().err
    assert shot.main(["--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "apt-get install chromium chromium-driver" in err and len(err.strip().splitlines()) == 1
