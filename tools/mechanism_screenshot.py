"""Screenshot check of the robot view: does Rerun's web viewer draw the mechanism?

    python -m tools.mechanism_screenshot [--rrd PATH] [--out shot.png] [--timeout S]

Writes a short recording of the robot moving (or takes ``--rrd``) with a blueprint holding
only the mechanism view, serves it with ``rerun --serve-web --bind 127.0.0.1`` (the web
viewer and its gRPC server on free loopback ports, usage analytics off), opens it in headless
Chromium through selenium with software rendering (SwiftShader: no GPU needed), saves a
screenshot, and checks that the legs' colours are on it. Chromium is started with its
background services off, every host name but loopback unresolvable and a dead proxy for
anything else, so nothing leaves the machine.

Needs Debian's ``chromium`` and ``chromium-driver`` and selenium (``pip install -e '.[screenshot]'``);
none of them is a dependency of the project. Exit status: 0 the mechanism is on the screenshot,
1 it is not (the screenshot is kept to look at), 2 a tool is missing or bad input.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path

import numpy as np

from user_errors import UserError

LOOPBACK = "127.0.0.1"
#: Colours the check looks for (tools.mechanism): legs 2 and 3, which no other entity of the
#: check's blueprint uses.
_LEG_RGB = ((255, 127, 14), (44, 160, 44))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def _chromium() -> tuple[str, str]:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver") or shutil.which("chromium-driver")
    if browser is None or driver is None:
        raise UserError("headless Chromium is not installed: apt-get install chromium chromium-driver")
    try:
        import selenium  # noqa: F401
    except ImportError:
        raise UserError("selenium is not installed: pip install selenium") from None
    return browser, driver


def write_demo_recording(path: Path, n: int = 2000) -> Path:
    """A recording of the robot moving on a small circle, with a blueprint of the mechanism only."""
    import rerun as rr
    import rerun.blueprint as rrb

    from dualv import kinematics as kin
    from dualv.description import load_description
    from rt_controller.telemetry.record import empty_records
    from tools import mechanism
    from tools.recording import RecordingWriter, open_recording

    desc = load_description()
    geo = desc.geometry()
    r = empty_records(n)
    r["cycle"] = np.arange(n)
    r["time"] = r["cycle"] * 1e-3
    t = np.linspace(0, 2 * np.pi, n)
    r["pose"] = np.stack([0.03 * np.cos(t), 0.03 * np.sin(t), 0.1 * np.sin(t)], axis=1)
    r["pose_d"] = r["pose"] + np.array([0.01, 0.0, 0.05])
    for k in range(n):
        if kin.ik(geo, r["pose"][k], r["q"][k]) != kin.IK_OK or kin.ik(geo, r["pose_d"][k], r["q_d"][k]) != kin.IK_OK:
            raise UserError("the demonstration path leaves the workspace of the default robot")
    meta = {"controller": "edcal", "scenario": "nominal", "description": desc.name, "theta_lumped": [2.111, 0.016865]}
    rec = open_recording(meta, path=path)
    try:
        x, y = mechanism.view_bounds(geo)
        view = rrb.Spatial2DView(origin="mechanism", name="Robot", visual_bounds=rrb.VisualBounds2D(x_range=x, y_range=y))
        rec.send_blueprint(rrb.Blueprint(view, collapse_panels=True))
        w = RecordingWriter(rec, meta=meta)
        w.write(r)
        rec.flush()
    finally:
        rec.disconnect()
    return path


def _has_colour(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 12, min_pixels: int = 30) -> bool:
    diff = np.abs(img[..., :3].astype(int) - np.array(rgb)).max(axis=-1)
    return int((diff <= tol).sum()) >= min_pixels


def screenshot(rrd: Path, out: Path, timeout_s: float = 60.0) -> dict:
    """Serve ``rrd``, take a headless Chromium screenshot of the web viewer, check it."""
    browser, driver = _chromium()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from tools.recording import disable_rerun_analytics, rerun_executable, viewer_environment

    exe = rerun_executable()
    if exe is None:
        raise UserError("the `rerun` executable was not found; reinstall rerun-sdk")
    disable_rerun_analytics()
    web, grpc = _free_port(), _free_port()
    server = subprocess.Popen([exe, "--serve-web", "--bind", LOOPBACK, "--web-viewer-port", str(web), "--port", str(grpc),
                               str(rrd)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              env=viewer_environment(), start_new_session=True)
    chrome = None
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            with socket.socket() as s:
                if s.connect_ex((LOOPBACK, web)) == 0:
                    break
            if server.poll() is not None or time.monotonic() > deadline:
                raise UserError(f"rerun --serve-web did not start: {server.stderr.read().decode()[-300:]}")
            time.sleep(0.2)
        opts = webdriver.ChromeOptions()
        opts.binary_location = browser
        for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--window-size=1280,800", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-pings", "--disable-domain-reliability", "--disable-client-side-phishing-detection",
                  # Nothing leaves the machine: every host but loopback resolves to nothing, and
                  # anything not on loopback would go to a proxy that does not exist.
                  "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
                  "--proxy-server=http://127.0.0.1:9", "--proxy-bypass-list=127.0.0.1"):
            opts.add_argument(a)
        chrome = webdriver.Chrome(service=Service(driver), options=opts)
        source = urllib.parse.quote(f"rerun+http://{LOOPBACK}:{grpc}/proxy", safe="")
        chrome.get(f"http://{LOOPBACK}:{web}/?url={source}&renderer=webgl")
        import matplotlib.image as mpimg

        found = {}
        while True:  # the viewer loads its wasm, then the data: poll until drawn or timeout
            time.sleep(2.0)
            chrome.save_screenshot(str(out))
            img = (mpimg.imread(out) * 255).astype(np.uint8)
            found = {str(rgb): _has_colour(img, rgb) for rgb in _LEG_RGB}
            if all(found.values()) or time.monotonic() > deadline:
                break
        return {"screenshot": str(out), "colours_found": found, "ok": all(found.values())}
    finally:
        if chrome is not None:
            chrome.quit()
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.mechanism_screenshot", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rrd", type=Path, help="recording to show (default: a short generated one)")
    ap.add_argument("--out", type=Path, default=Path("mechanism.png"), help="screenshot file (default mechanism.png)")
    ap.add_argument("--timeout", type=float, default=90.0, metavar="S", help="seconds to wait for the drawing")
    args = ap.parse_args(argv)
    try:
        with tempfile.TemporaryDirectory(prefix="edcal-shot-") as d:
            rrd = args.rrd
            if rrd is None:
                rrd = write_demo_recording(Path(d) / "mechanism.rrd")
            elif not rrd.exists():
                raise UserError(f"--rrd {rrd}: no such recording")
            result = screenshot(rrd, args.out, args.timeout)
    except UserError as exc:
        print(f"mechanism_screenshot: {exc}", file=sys.stderr)
        return 2
    print(f"{'mechanism drawn' if result['ok'] else 'mechanism NOT found'}: {result['colours_found']}; "
          f"screenshot {result['screenshot']}")
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    os.environ.setdefault("CI", "1")  # Rerun's documented off switch for usage analytics
    sys.exit(main())
