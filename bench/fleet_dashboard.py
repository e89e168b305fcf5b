"""A picture of the fleet's live dashboard: the README's ``docs/fleet-dashboard.png``.

Runs ``deploy/fleet-sim.toml`` (``--robots`` N, 20) with ``mirror.mode = "live"`` on fresh
loopback ports for ``--seconds`` (60), opens the mirror's served web viewer in headless Chromium
(:class:`adp_service.viewer.Viewer`, the system's ``chromium`` through Playwright, as
``tests/integration/test_browser.py`` does) and screenshots it every 5 s; the last screenshot
that :func:`adp_service.viewer.rendered` judges to show the run's data is written to ``--out``
(a PNG, palette-quantised with Pillow when it is installed, to stay small).

    python bench/fleet_dashboard.py [--robots 20] [--seconds 60] [--out docs/fleet-dashboard.png]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from fleet_soak import write_config  # noqa: E402

from adp_service.viewer import Viewer, rendered  # noqa: E402
from tests.integration.labkit import end, free_ports  # noqa: E402


def live_config(tmp: Path, n: int) -> Path:
    p = write_config(tmp, n)
    grpc, web = free_ports(2)
    text, k = re.subn(
        r'^mode = "record".*$',
        f'mode = "live"\ngrpc_port = {grpc}\nweb_port = {web}',
        p.read_text(),
        flags=re.M,
    )
    if k != 1:
        raise SystemExit("fleet-sim.toml: no [mirror] mode line")
    p.write_text(text)
    return p


def compress(src: Path, dst: Path) -> None:
    try:
        from PIL import Image
    except ImportError:
        shutil.copy(src, dst)
        return
    im = Image.open(src).convert("RGB").quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    im.save(dst, optimize=True)


def save(best: Path | None, out: Path, tmp: Path) -> int:
    """The screenshot ``best`` compressed to ``out``: exit code 0, or 1 when the viewer drew no
    data (``best`` None; its screenshots stay in ``tmp``)."""
    if best is None:
        print("the web viewer drew no data; see", tmp)
        return 1
    compress(best, out)
    print(f"{out}: {out.stat().st_size // 1024} KB (from {best})")
    return 0


def picture_recording(rrd: Path, out: Path, timeout: float = 400.0) -> int:
    """The recording ``rrd`` served by ``rerun --serve-web`` and opened in the same headless
    Chromium: the first screenshot showing its data (then one more, 10 s later, if it still
    does) goes to ``out``."""
    tmp = Path(tempfile.mkdtemp(prefix="fleet-dash-rrd-"))
    grpc, web = free_ports(2)
    rerun = Path(sys.executable).with_name("rerun")
    argv = [str(rerun), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc)]
    argv += ["--web-viewer-port", str(web), str(rrd)]
    log = open(tmp / "rerun.log", "w")
    srv = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    best = None
    try:
        time.sleep(3.0)
        t0 = time.time()
        with Viewer(url) as v:
            i = 0
            while time.time() < t0 + timeout:
                v.wait(10.0)
                shot = v.screenshot(tmp / f"shot-{i:02d}.png")
                look = rendered(shot)
                print(f"{time.time() - t0:5.1f} s: {look.why}", flush=True)
                i += 1
                if look.ok and look.data:
                    if best is not None:
                        best = shot
                        break
                    best = shot
    finally:
        end(srv, 10.0, group=True)
        log.close()
    return save(best, out, tmp)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--out", default=str(ROOT / "docs" / "fleet-dashboard.png"))
    ap.add_argument(
        "--recording",
        metavar="RRD",
        help="instead of a live run: serve this recording (rerun --serve-web) and picture it",
    )
    a = ap.parse_args(argv)
    if a.recording:
        return picture_recording(Path(a.recording), Path(a.out))
    tmp = Path(tempfile.mkdtemp(prefix="fleet-dash-"))
    cfg = live_config(tmp, a.robots)
    argv_ = [sys.executable, "-m", "adp_service.cli", "--config", str(cfg)]
    argv_ += ["--robots", str(a.robots), "--duration", str(a.seconds)]
    argv_ += ["--run-dir", str(tmp / "run")]
    log_path = tmp / "lab.log"
    log = open(log_path, "w")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}  # the viewer's URL line as it is printed
    lab = subprocess.Popen(
        argv_, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=env
    )
    best = None
    try:
        url = None
        t0 = time.time()
        while url is None and time.time() < t0 + 90:
            time.sleep(0.5)
            m = re.search(r"mirror: web viewer (http://\S+)", log_path.read_text())
            url = m.group(1) if m else None
            if lab.poll() is not None:
                raise SystemExit(f"lab ended early:\n{log_path.read_text()[-2000:]}")
        if url is None:
            raise SystemExit("no web viewer URL in 90 s")
        print(f"viewer {url}", flush=True)
        with Viewer(url) as v:
            t_end = None
            i = 0
            while True:
                v.wait(5.0)
                shot = v.screenshot(tmp / f"shot-{i:02d}.png")
                look = rendered(shot)
                print(f"{time.time() - t0:5.1f} s: {look.why}", flush=True)
                if look.ok and look.data:
                    best = shot
                i += 1
                if lab.poll() is not None:
                    t_end = t_end or time.time()
                    if best is not None or time.time() - t_end > 60:
                        break
    finally:
        end(lab, 30.0, group=True)
        log.close()
    return save(best, Path(a.out), tmp)


if __name__ == "__main__":
    sys.exit(main())
