"""The live dashboard in a real browser: the lab with ``mirror.mode = "live"``, its served web
viewer opened in headless Chromium (the system's ``chromium`` through Playwright), a screenshot
judged by its pixels, and the control loop's figures while the browser was open.

The screenshot is kept: ``out/ci/browser-dashboard.png`` (and the one taken while the viewer
was still loading, ``browser-loading.png``) beside ``browser-figures.json``.  The browser
and Playwright's driver are ended by the test, the lab by the ``nodes`` harness.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest

from adp_service.viewer import Viewer, chromium_path, rendered

from .labkit import Lab, events_of, free_ports, report, wait_for, write_config

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "out" / "ci"
DURATION = 40.0  # s of trajectory: the wasm loads in 10-30 s here, then 10 s or more of live view
LOAD_TIMEOUT = 60.0  # s for the viewer's wasm to start
DRAW_TIMEOUT = 60.0  # s after the lab ended for the viewer to draw the run's data
SETTLE_QUIET = 7.57  # s: the sim lab's settle time on a quiet host (README)


def _browser_or_skip():
    try:
        import playwright  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):
            raise
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    if chromium_path() is None:
        if os.environ.get("CI"):
            pytest.fail("no chromium on PATH: .ci/run installs it")
        pytest.skip("no chromium on PATH (apt-get install chromium)")


def test_live_dashboard_renders_in_headless_chromium_and_the_loop_keeps_its_timing(tmp_path, nodes):
    _browser_or_skip()
    grpc, web = free_ports(2)
    config = write_config(tmp_path, mirror={"mode": "live", "grpc_port": grpc, "web_port": web})
    lab = Lab(config, tmp_path / "run", DURATION, nodes=nodes)
    out = nodes.wait_output("launcher", "mirror: web viewer http", timeout=60.0)
    url = next(
        w
        for ln in out.splitlines()
        if "mirror: web viewer" in ln
        for w in ln.split()
        if w.startswith("http://")
    )
    t_open = time.time()
    lags = []
    with Viewer(url) as viewer:
        renderer = viewer.renderer()
        viewer.screenshot(tmp_path / "loading.png")
        wait_for(viewer.ready, LOAD_TIMEOUT, "the web viewer's wasm", step=0.5)
        t_ready = time.time()
        shot = tmp_path / "dashboard.png"
        # while the lab runs, then (the viewer keeps what it received) until the run's data is
        # drawn and sampled, for DRAW_TIMEOUT s at most: a viewer behind real time draws it late
        t_end = None
        f0, tf0 = viewer.frames(), time.time()
        while True:
            viewer.wait(5.0)
            f1, tf1 = viewer.frames(), time.time()
            fps = round((f1 - f0) / (tf1 - tf0), 2)
            got = viewer.lag()
            if got is not None and got[0] is not None:
                lags.append((round(time.time() - t_open, 1), round(got[0], 2), got[1], fps))
            f0, tf0 = viewer.frames(), time.time()
            if lab.proc.poll() is None:
                continue
            t_end = t_end or time.time()
            drawn = rendered(viewer.screenshot(shot)).data
            # and one sample of what it holds (its wasm may have taken most of the run to load)
            if (drawn and lags) or time.time() - t_end > DRAW_TIMEOUT:
                t_drawn = time.time()
                break
        pid = viewer.pid
    gone = pid is None or not Path(f"/proc/{pid}").exists() or _zombie(pid)
    assert gone, "the browser outlived the test"
    assert lab.wait(90.0) == 0, lab.output()[-2000:]

    looks = rendered(shot)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(shot, ARTIFACTS / "browser-dashboard.png")
    shutil.copy(tmp_path / "loading.png", ARTIFACTS / "browser-loading.png")
    s = lab.summary()
    lat = s["latency_ms"]
    stale = [e for e in events_of(lab.run_dir) if e.get("kind") == "stale_pose"]
    mirror = json.loads((lab.run_dir / "mirror-stats.json").read_text())
    rt = {
        n: json.loads((lab.run_dir / f"{n}-realtime.json").read_text())
        for n in ("controller", "bridge", "sim")
    }
    figures = report(
        "browser",
        settle_s=s["settle_s"],
        p50_ms=lat["p50"],
        p99_ms=lat["p99"],
        max_ms=lat["max"],
        dropped=s["dropped"],
        stale_stops=len(stale),
        viewer_load_s=round(t_ready - t_open, 1),
        viewer_lag_s=lags,  # (s since opened, lag s, rows held, frames a second)
        live=mirror["live"],
        realtime={
            n: (r.get("realtime"), r["threads"], r["reapplied_threads"]) for n, r in rt.items()
        },
        renderer=renderer,
        rendered=looks.why,
        drawn_s=round(t_drawn - t_open, 1),
        colored=looks.colored,
        distinct=looks.distinct,
        background=looks.background,
    )
    (ARTIFACTS / "browser-figures.json").write_text(json.dumps(figures, indent=2, default=str))

    # the viewer drew the dashboard (the loading page did not), and the run's data in it
    assert looks.ok and looks.data, figures
    assert not rendered(tmp_path / "loading.png").ok
    assert lags and lags[-1][2] > 0, lags
    # the control loop, with the browser open on the same host: it settles and never stops for a
    # stale pose.  Bounds generous enough for a host loaded past its cores by other work (a
    # settle of 17.1 s was seen at load 9 with other labs at real-time priority beside it); the
    # issue's targets (settle within 5 %, max under 100 ms) are bench/loop_under_load.py's
    assert s["settle_s"] is not None and s["settle_s"] <= 3.0 * SETTLE_QUIET, figures
    assert not stale, stale[:3]
    assert lat["max"] < 250.0, figures  # past the 200 ms pose timeout a stall is a stale stop
    # where real time is allowed, every thread of the control path ended under it: one thread
    # at normal priority holding a node's GIL while the browser takes the CPU stalls the node
    for n, r in rt.items():
        if r.get("realtime"):
            assert set(r["threads"]) == {f"{r['policy']} {r['priority']}"}, (n, r["threads"])


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True
