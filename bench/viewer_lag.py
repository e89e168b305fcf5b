"""Where the live web viewer's limit lies: the mirror's live stream, fed synthetic lab traffic, in
headless Chromium, with the viewer's lag and frame rate sampled every 5 s.

The mirror's own logger (:class:`adp_service.mirror._Logger`) gets what one robot of the sim lab
sends at 120 Hz (poses, references, commands, controller states; link statistics at 10 Hz) and
streams it exactly as the mirror does (decimated to ``--rate``, a fast flush every ``--flush`` s,
the slow entities every fourth) to a gRPC server and a served web viewer, opened in headless
Chromium (:class:`adp_service.viewer.Viewer`, software WebGL).  No lab runs, so what is measured
is the viewer: its frame rate (requestAnimationFrame callbacks a second: the page's main thread
is free that often) and its lag (now minus the newest ``stamp`` it holds).  Run the variants one
after another, on the same host load, and compare within one invocation:

    python bench/viewer_lag.py [--duration 40] [--variants default,small,xy,plots,flush1]

Variants: ``default`` (the live lab dashboard: plots and trails of the last 20 s, 1600x1000,
flush 0.5 s, WebGL2 on SwiftShader); ``unbounded`` (every plot the whole run, as before);
``dpr05`` (device pixel ratio 0.5: a quarter of the pixels, same layout); ``llvmpipe`` (WebGL2
on Mesa's llvmpipe instead of SwiftShader); ``webgl`` / ``llvmpipe_webgl`` (the viewer told
to draw with WebGL, ``&renderer=webgl``, not WebGPU); ``small`` (800x500);
``xy`` (the x-y plane alone); ``plots`` (one robot's plots alone); ``flush1`` / ``flush025``
(flush every 1 s / 0.25 s); ``notime`` (the time panel collapsed: no difference measured at
load 12-16).
"""

from __future__ import annotations

import math
import os
import re
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import quote

from benchkit import free_ports, parser, write_json

_GPU_WORDS = re.compile(r"webgpu|webgl|wgpu|backend|adapter|renderer|software", re.I)

VARIANTS = {
    "default": {},
    "unbounded": {"layout": "unbounded"},
    "dpr05": {"scale": 0.5},
    "llvmpipe": {"gl": "llvmpipe"},
    "webgl": {"renderer": "webgl"},
    "llvmpipe_webgl": {"gl": "llvmpipe", "renderer": "webgl"},
    "small": {"width": 800, "height": 500},
    "xy": {"layout": "xy"},
    "plots": {"layout": "plots"},
    "flush1": {"flush": 1.0},
    "flush025": {"flush": 0.25},
    "notime": {"layout": "notime"},
}


def _blueprint(layout: str, robots: list[str]):
    import rerun.blueprint as rrb

    from adp_service import dashboard as db

    if layout == "lab":  # the live stream's: plots and trails of the last LIVE_WINDOW_S
        return db.lab_blueprint(robots, None, db.LIVE_WINDOW_S)
    if layout == "unbounded":  # the whole run in every plot, as before the window
        return db.lab_blueprint(robots)
    if layout == "notime":  # the lab dashboard with the time panel collapsed
        bp = db.lab_blueprint(robots, None, db.LIVE_WINDOW_S)
        bp.time_panel = rrb.TimePanel(timeline=db.TIMELINE_STAMP, state="collapsed")
        return bp
    panels = (rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))
    time_panel = rrb.TimePanel(timeline=db.TIMELINE_STAMP)
    if layout == "xy":
        return rrb.Blueprint(db._xy_view(robots, (db.TIMELINE_STAMP,)), *panels, time_panel)
    if layout == "plots":
        p = db.RobotPaths(robots[0])
        views = [db._series(g, p.group(g)) for g in ("error", "weights", "cmd", "wheels")]
        views += [db._series(g, p.group(g)) for g in ("link/rtt_ms", "latency", "cost")]
        return rrb.Blueprint(rrb.Vertical(*views), *panels, time_panel)
    raise ValueError(layout)


def _feed(lg, robot: str, stop: threading.Event, flush: float) -> None:
    """120 Hz of one robot's traffic into the logger, flushed as the mirror's worker does."""
    from adp_service import messages as m

    t0 = time.time()
    seq, t_file, t_live, n_live = 0, t0 + 0.05, t0 + flush, 0
    while not stop.is_set():
        time.sleep(1 / 120)
        now = time.time()
        seq, t = seq + 1, now - t0
        x, y = math.cos(0.2 * t), math.sin(0.2 * t)
        head = {"schema": 1, "robot": robot, "seq": seq, "stamp": now}
        for msg in (
            m.Pose(**head, x=x, y=y, theta=0.2 * t % 3.0, capture_time=now - 0.001),
            m.Reference(**head, t=t, x=x, y=y, theta=0.0, v=0.1, w=0.2),
            m.WheelCommand(
                **head, w_left=1.0, w_right=1.1, v=0.1, w=0.2, stop=False, pose_time=now - 0.002
            ),
            m.ControllerState(
                **head,
                t=t,
                law="adp_fxt",
                mode="tracking",
                z=(0.1 * math.sin(t), 0.05, 0.0),
                u=(0.1, 0.2),
                W=[0.1 * i * math.sin(t) for i in range(6)],
                Jc=t,
                Je=t,
                latency_ms=0.5,
            ),  # fmt: skip
        ):
            lg.add(("msg", "k", msg, now))
        if seq % 12 == 0:
            link = m.LinkStats(
                **head, sent=seq, acked=seq, lost=0, rejected=0, loss=0.0, rtt_ms_last=1.0,
                rtt_ms_p50=1.0, rtt_ms_p99=2.0,
            )  # fmt: skip
            lg.add(("msg", "k", link, now))
        if now >= t_file:
            lg.flush()
            t_file = now + 0.05
        if now >= t_live:
            n_live += 1
            lg.flush_live(slow=n_live % 4 == 0)
            t_live = now + flush


def run_variant(name: str, duration: float) -> dict:
    import rerun as rr

    from adp_service.mirror import _Logger
    from adp_service.viewer import LLVMPIPE_ARGS, Viewer

    v = {
        "width": 1600,
        "height": 1000,
        "layout": "lab",
        "flush": 0.5,
        "scale": 1.0,
        "gl": "swiftshader",
        "renderer": "auto",
        **VARIANTS[name],
    }
    grpc, web = free_ports(2)
    rid = f"viewer-lag-{name}-{time.time_ns()}"
    robots = ["qbot1"]
    with tempfile.TemporaryDirectory() as d:
        rec = rr.RecordingStream("adp-service", recording_id=rid)
        rec.save(Path(d) / "file.rrd")
        live = rr.RecordingStream("adp-service", recording_id=rid)
        live.set_sinks(rr.GrpcServerSink("127.0.0.1", grpc))
        uri = f"rerun+http://127.0.0.1:{grpc}/proxy"
        rr.serve_web_viewer(web_port=web, open_browser=False, connect_to=uri)
        for s in (rec, live):
            s.send_blueprint(_blueprint(v["layout"], robots))
        lg = _Logger(rec, robots, live, 30.0)
        stop = threading.Event()
        feeder = threading.Thread(target=_feed, args=(lg, robots[0], stop, v["flush"]))
        feeder.start()
        t0 = time.time()
        samples = []
        try:
            url = f"http://127.0.0.1:{web}/?url={quote(uri, safe='')}"
            if v["renderer"] != "auto":  # the viewer's own switch: WebGPU or WebGL
                url += f"&renderer={v['renderer']}"
            args = LLVMPIPE_ARGS if v["gl"] == "llvmpipe" else None
            with Viewer(url, v["width"], v["height"], args, v["scale"]) as viewer:
                renderer = viewer.renderer()
                while not viewer.ready() and time.time() - t0 < 120:
                    viewer.wait(0.5)
                ready = time.time() - t0
                fc0, tf0 = viewer.frames(), time.time()
                while time.time() - t0 < duration:
                    viewer.wait(5.0)
                    fc, tf = viewer.frames(), time.time()
                    got = viewer.lag()
                    samples.append(
                        {
                            "t": round(tf - t0, 1),
                            "fps": round((fc - fc0) / (tf - tf0), 2),
                            "lag": None if not got or got[0] is None else round(got[0], 2),
                        }
                    )
                    fc0, tf0 = viewer.frames(), time.time()
                said = [c for c in viewer.console if _GPU_WORDS.search(c)][:4]
        finally:
            stop.set()
            feeder.join(5)
            for s in (rec, live):
                s.disconnect()
        sends = lg.live_stats()["sends"] if lg.live_stats() else 0
    return {
        "variant": name,
        **v,
        "ready_s": round(ready, 1),
        "webgl_renderer": renderer,
        "console": said,
        "samples": samples,
        "live_sends": sends,
        "load": round(os.getloadavg()[0], 1),
    }


def main(argv=None) -> int:
    ap = parser(__doc__, "write the samples as JSON")
    ap.add_argument("--duration", type=float, default=40.0, help="s per variant (default 40)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants")
    a = ap.parse_args(argv)
    rows = []
    for name in [x for x in a.variants.split(",") if x]:
        print(f"  {name} ({a.duration:g} s)...", file=sys.stderr, flush=True)
        rows.append(run_variant(name, a.duration))
    print(
        "viewer lag: the mirror's live stream of one robot in headless Chromium (software WebGL);"
        " per variant the lag (s) and frames a second sampled every 5 s, and the host load"
        " average at its end\n"
    )
    print(
        f"{'variant':<10}{'size':>10}{'scale':>6}{'gl':>12}{'layout':>10}{'flush':>6}{'load':>6}"
        "  lag s / fps"
    )
    for r in rows:
        s = " ".join(f"{x['lag']}/{x['fps']}" for x in r["samples"])
        size = f"{r['width']}x{r['height']}"
        print(
            f"{r['variant']:<10}{size:>10}{r['scale']:>6}{r['gl']:>12}{r['layout']:>10}"
            f"{r['flush']:>6}{r['load']:>6}  {s}"
        )
    for r in rows:
        print(f"  {r['variant']}: {r['webgl_renderer']}; the viewer said: {r['console']}")
    write_json(a.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
