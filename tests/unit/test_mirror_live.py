"""The live stream's decimation and grouping (adp_service.mirror._Columns), without Rerun sinks."""

from __future__ import annotations

from adp_service.dashboard import LIVE_GROUPS, RobotPaths, live_series_styles, series_styles
from adp_service.mirror import _Columns

T0 = 1.8e9


def kept(cols: _Columns, path: str = "/world/r/robot") -> int:
    return sum(g.n for (p, _, _), g in cols._groups.items() if p == path)


def test_120_hz_in_30_hz_out_per_entity_on_the_stamp_grid():
    cols = _Columns(30.0)
    for i in range(1200):  # 10 s at 120 Hz, with 1 ms of jitter
        t = T0 + i / 120 + (0.001 if i % 2 else 0.0)
        cols.add("/world/r/robot", "point", {"stamp": t}, (0.0, 0.0))
        cols.add("/plots/r/cmd", "scalars", {"stamp": t}, (0.1, 0.2))
    assert kept(cols) == 300 and kept(cols, "/plots/r/cmd") == 300  # 30 Hz, not 24
    assert cols.skipped == 2 * 900 and cols.pending == 600


def test_text_always_kept_and_a_gap_restarts_the_grid():
    cols = _Columns(30.0)
    for i in range(10):
        cols.add("/log/x", "text", {"stamp": T0 + i * 1e-3}, ("line", "INFO"))
    assert kept(cols, "/log/x") == 10
    cols.add("/world/r/robot", "point", {"stamp": T0}, (0.0, 0.0))
    cols.add("/world/r/robot", "point", {"stamp": T0 + 5.0}, (0.0, 0.0))  # after a pause
    cols.add("/world/r/robot", "point", {"stamp": T0 + 5.02}, (0.0, 0.0))
    cols.add("/world/r/robot", "point", {"stamp": T0 + 5.034}, (0.0, 0.0))
    assert kept(cols) == 3
    assert cols.oldest == T0


def test_without_a_rate_every_row_is_kept():
    cols = _Columns()
    for i in range(100):
        cols.add("/world/r/robot", "point", {"stamp": T0 + i * 1e-4}, (0.0, 0.0))
    assert kept(cols) == 100 and cols.skipped == 0


def test_live_groups_style_every_series_of_the_file():
    """Each grouped entity's names are the file's series names, in order."""
    live = dict(live_series_styles("r", 6))
    file = series_styles("r", 6)
    for g in LIVE_GROUPS:
        path = RobotPaths("r").group(g)
        leaves = [a for p, a in file if p.startswith(path + "/")]
        names = [str(n) for n in live[path].as_component_batches()[0].as_arrow_array().to_pylist()]
        assert len(names) == len(leaves) and len(leaves) >= 2, g


# --- a fleet's frames, logged as one batch each and read back from the recording -------------

N_ROBOTS = 100
FRAMES = 240  # 2 s at 120 Hz


def _fleet_recording(tmp_path, live: bool = True):
    """Feed the mirror's logger 2 s of a 100-robot fleet (frames, one robot's per-robot
    messages too) and return the file's and the live stream's chunks."""
    import rerun as rr
    from rerun.chunk import RrdReader

    from adp_service import messages as m
    from adp_service.mirror import _Logger

    ids = [f"r{i:03d}" for i in range(N_ROBOTS)]
    rec = rr.RecordingStream("adp-service", recording_id="fleet")
    rec.save(tmp_path / "file.rrd")
    live_rec = None
    if live:
        live_rec = rr.RecordingStream("adp-service", recording_id="fleet")
        live_rec.save(tmp_path / "live.rrd")
    lg = _Logger(rec, ids, live_rec, 30.0)
    for k in range(FRAMES):
        t = T0 + k / 120
        valid = [not (k >= FRAMES // 2 and i == 7) for i in range(N_ROBOTS)]  # r007 lost
        frame = m.PoseFrame(
            schema=1, robot="sim", seq=k, stamp=t, frame=k, capture_time=t - 0.001, ids=ids,
            x=[float(i) for i in range(N_ROBOTS)], y=[0.1 * k] * N_ROBOTS,
            theta=[0.0] * N_ROBOTS, valid=valid,
        )  # fmt: skip
        lg.add(("msg", "frame", frame, t))
        for i, r in enumerate(ids[:3]):
            ref = m.Reference(
                schema=1, robot=r, seq=k, stamp=t, t=k / 120, x=i + 0.5, y=0.0, theta=0.0,
                v=0.1, w=0.0,
            )  # fmt: skip
            lg.add(("msg", "k", ref, t))
        cmd = m.CommandFrame(
            schema=1, robot="bridge", seq=k, stamp=t + 0.002, pose_frame=k, pose_time=t - 0.001,
            ids=ids, w_left=[1.0] * N_ROBOTS, w_right=[1.0] * N_ROBOTS,
            v=[0.01 * i for i in range(N_ROBOTS)], w=[0.0] * N_ROBOTS,
            stop=[i == 7 for i in range(N_ROBOTS)],
        )  # fmt: skip
        lg.add(("msg", "cmd", cmd, t))
        if k % 6 == 5:
            lg.flush()
        if k % 60 == 59:
            lg.flush_live()
    lg.flush()
    lg.flush_live()
    for s in (rec, live_rec) if live_rec is not None else (rec,):
        s.flush()
        s.disconnect()
    file = list(RrdReader(tmp_path / "file.rrd").stream())
    return file, (list(RrdReader(tmp_path / "live.rrd").stream()) if live else None)


def _rows(chunks, entity):
    """The (non-static) rows of one entity: a list of per-row instance lists of its first data
    column (positions, scalars)."""
    out = []
    for ch in chunks:
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        name = next(n for n in rb.schema.names if ":" in n and n.split(":")[1] in
                    ("positions", "scalars", "vectors"))  # fmt: skip
        out += rb.column(name).to_pylist()
    return out


def test_a_fleet_frame_is_one_row_of_every_robot_in_the_recording(tmp_path):
    file, live = _fleet_recording(tmp_path)
    robots = _rows(file, "/world/fleet/robots")
    assert len(robots) == FRAMES  # one row per frame, not one per robot (references: from the
    # second frame on, the first came before any)
    assert len(robots[0]) == N_ROBOTS and len(robots[-1]) == N_ROBOTS - 1  # the lost one left out
    assert robots[0][5] == [5.0, 0.0]
    assert len(_rows(file, "/world/fleet/trail")) == FRAMES
    assert len(_rows(file, "/world/fleet/heading")) == FRAMES
    # the framed robots' newest references, live only: the file has each robot's own
    assert not _rows(file, "/world/fleet/reference")
    refs = _rows(live, "/world/fleet/reference")
    assert 55 <= len(refs) <= 62 and [p[0] for p in refs[-1]] == [0.5, 1.5, 2.5]  # at 30 Hz
    v = _rows(file, "/plots/fleet/v/bridge")
    assert len(v) == FRAMES and len(v[0]) == N_ROBOTS and abs(v[0][50] - 0.5) < 1e-12
    stopped = _rows(file, "/plots/fleet/stopped/bridge")
    assert stopped[0] == [1.0]
    latency = _rows(file, "/plots/fleet/latency_ms/bridge")
    assert abs(latency[0][0] - 3.0) < 1e-3  # ms, from Unix stamps
    # the fleet's entities stay few whatever the number of robots: no per-robot pose entities
    entities = {ch.entity_path for ch in file if not ch.is_static}
    assert not any(e.startswith("/world/r0") and "robot" in e for e in entities)
    assert len([e for e in entities if e.startswith("/world/fleet")]) == 3
    # labels follow the bodies of the frame: logged again when r007 was lost
    labels = [
        row
        for ch in file
        if ch.entity_path == "/world/fleet/robots" and ch.is_static
        for row in ch.to_record_batch().column("Points2D:labels").to_pylist()
    ]
    assert labels and len(labels[-1]) == N_ROBOTS - 1 and "r007" not in labels[-1]


def test_the_live_stream_of_a_fleet_is_decimated_and_leaves_out_unpanelled_robots(tmp_path):
    file, live = _fleet_recording(tmp_path)
    robots = _rows(live, "/world/fleet/robots")
    assert 55 <= len(robots) <= 62  # 2 s at 30 Hz
    live_entities = {ch.entity_path for ch in live if not ch.is_static}
    # robots seen in frames are drawn by the fleet's entities; a 100-robot lab's panels are
    # its first robot's only
    assert not any(e.startswith("/world/r0") for e in live_entities), live_entities
    assert {e for e in live_entities if e.startswith("/plots/r")} <= {
        e for e in live_entities if e.startswith("/plots/r000/")
    }
    # a flush sends a handful of chunks, not one per robot
    assert len([ch for ch in live if not ch.is_static]) <= 5 * 12  # 4 flushes and the last
    # the file still has every robot's own reference
    assert len(_rows(file, "/world/r001/reference")) == FRAMES


def test_panel_robots_default_and_pick():
    from adp_service.dashboard import lab_blueprint, panel_robots

    assert panel_robots(["a", "b"]) == ["a", "b"]
    many = [f"r{i}" for i in range(100)]
    assert panel_robots(many) == ["r0"]
    assert panel_robots(many, ["r50", "r7", "zz"]) == ["r7", "r50"]
    lab_blueprint(many)  # builds: one tab of panels and the fleet tab, not 100
    lab_blueprint(["a"], panels=[])


# --- what the live stream sends less often ----------------------------------------------------


def test_live_slow_is_the_histories_and_the_second_tab():
    from adp_service.dashboard import live_slow

    slow = [
        "/world/q/trail",
        "/world/q/reference_path",
        "/world/fleet/trail",
        "/plots/q/wheels",
        "/plots/q/link/rtt_ms",
        "/plots/q/link/loss",
        "/plots/q/latency/controller_ms",
        "/plots/q/cost",
        "/plots/fleet/v/bridge",
    ]
    fast = [
        "/world/q/robot",
        "/world/q/heading",
        "/world/q/reference",
        "/world/fleet/robots",
        "/plots/q/error",
        "/plots/q/weights",
        "/plots/q/cmd",
        "/log/controller",
    ]
    assert [p for p in slow if not live_slow(p)] == []
    assert [p for p in fast if live_slow(p)] == []


class _Sink:
    """Stands in for a RecordingStream: the entity of each send_columns call."""

    def __init__(self):
        self.sent: list[str] = []

    def send_columns(self, path, indexes, columns):
        self.sent.append(path)


def test_a_fast_flush_keeps_the_slow_entities_for_the_next_slow_one():
    from adp_service.dashboard import live_slow

    cols, sink = _Columns(30.0), _Sink()
    for i in range(60):
        t = T0 + i / 120
        cols.add("/world/r/robot", "point", {"stamp": t}, (0.0, 0.0))
        cols.add("/world/r/trail", "point", {"stamp": t - 1.0}, (0.0, 0.0))
    assert cols.oldest == T0 - 1.0
    oldest = cols.flush(sink, live_slow)
    assert sink.sent == ["/world/r/robot"] and oldest == T0
    assert cols.pending == 15 and cols.oldest == T0 - 1.0  # the trail's rows wait
    assert cols.flush(sink) == T0 - 1.0 and sink.sent[-1] == "/world/r/trail"
    assert cols.pending == 0 and cols.oldest is None and cols.sent == 30


def _time_ranges(tmp_path, bp) -> dict[str, set]:
    """Per blueprint entity with a VisibleTimeRanges: the set of (timeline, start) it has."""
    import rerun as rr
    from rerun.chunk import RrdReader

    rec = rr.RecordingStream("adp-service", recording_id="bp")
    rec.save(tmp_path / "bp.rrd")
    rec.send_blueprint(bp)
    rec.disconnect()
    rd = RrdReader(tmp_path / "bp.rrd")
    out: dict[str, set] = {}
    for ch in rd.stream(store=rd.blueprints()[0]):
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            if name.startswith("VisibleTimeRanges:"):
                rows = rb.column(name).to_pylist()
                out[ch.entity_path] = {
                    (r["timeline"], r["range"]["start"]) for row in rows for r in row or []
                }
    return out


def test_the_live_blueprint_draws_a_bounded_window_and_the_file_the_whole_run(tmp_path):
    from adp_service.dashboard import LIVE_WINDOW_S, lab_blueprint

    window = -int(LIVE_WINDOW_S * 1e9)
    live = _time_ranges(tmp_path, lab_blueprint(["a", "b"], None, LIVE_WINDOW_S))
    views = {p for p in live if p.endswith("/VisibleTimeRanges")}  # the time-series views
    trails = {p for p in live if p.endswith(("/trail/visualizers", "/reference_path/visualizers"))}
    assert len(views) == 2 * 8 + 4  # every plot of both robots' tabs and the fleet tab
    assert len(trails) == 2 * 2 + 2
    for p in views | trails:
        assert live[p] == {(t, window) for t in ("stamp", "capture_time", "trajectory_time")}
    whole = _time_ranges(tmp_path, lab_blueprint(["a", "b"]))
    assert not any(p.endswith("/VisibleTimeRanges") for p in whole)  # plots: the whole run
    assert all(s is None for p in whole for _, s in whole[p])  # trails: all history
