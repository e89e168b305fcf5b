"""The mirror's file: few, large chunks (a chunk per entity when it is due, a robot's series
groups one entity each), and nothing gathered lost at a clean end."""

from __future__ import annotations

import collections
import time

import numpy as np
import pytest

from adp_service import messages as m
from adp_service import mirror as mirror_mod
from adp_service.config import Config
from adp_service.keys import Keys
from adp_service.mirror import ENTITY_AGE, ENTITY_ROWS, _Columns, _Logger
from adp_service.runtime import Counters, EventLog
from tests.samples import command, controller_state, link_stats

T0 = 1.8e9


class _Sink:
    """Stands in for a RecordingStream: the entity and row count of each send_columns call."""

    def __init__(self):
        self.sent: list[tuple[str, int]] = []

    def send_columns(self, path, indexes, columns):
        self.sent.append((path, len(indexes[0].as_arrow_array())))


def test_an_entity_goes_out_when_it_has_its_rows_or_its_age_and_text_every_flush():
    cols, sink = _Columns(), _Sink()
    rows, age = 120, 10.0  # 1 s of a 120 Hz stream; 10 s
    for i in range(rows):
        t = T0 + i / 120
        cols.add("/world/fleet/robots", "points", {"stamp": t}, [(0.0, 0.0)] * 3)
        if i % 10 == 0:  # 12 Hz: one robot's states
            cols.add("/plots/r/error", "scalars", {"stamp": t}, (0.1, 0.2, 0.3))
    cols.add("/log/controller", "text", {"stamp": T0 + 0.5}, ("line", "INFO"))
    cols.flush_due(sink, rows, age)
    assert sink.sent == [("/world/fleet/robots", rows), ("/log/controller", 1)]
    assert cols.pending == 12  # the states wait
    # the newest row gathered is the clock: `age` s after the first state, it goes too
    cols.add("/world/fleet/robots", "points", {"stamp": T0 + age - 0.01}, [(0.0, 0.0)])
    cols.flush_due(sink, rows, age)
    assert len(sink.sent) == 2  # one row short of the age, and one fleet row only
    cols.add("/world/fleet/robots", "points", {"stamp": T0 + age}, [(0.0, 0.0)])
    cols.flush_due(sink, rows, age)
    assert sink.sent[2:] == [("/plots/r/error", 12)] and cols.pending == 2
    cols.flush(sink)  # the end: everything
    assert sink.sent[3:] == [("/world/fleet/robots", 2)] and cols.pending == 0
    assert cols.sent == rows + 1 + 12 + 2


def test_the_rule_defaults_to_the_modules_rows_and_age():
    cols, sink = _Columns(), _Sink()
    for i in range(ENTITY_ROWS - 1):
        cols.add("/world/fleet/robots", "point", {"stamp": T0 + i * 1e-3}, (0.0, 0.0))
    cols.add("/plots/r/loss", "scalar", {"stamp": T0}, 0.0)
    cols.add("/plots/r/loss", "scalar", {"stamp": T0 + ENTITY_AGE - 0.5}, 0.0)
    cols.flush_due(sink)
    assert sink.sent == []
    cols.add("/world/fleet/robots", "point", {"stamp": T0 + ENTITY_AGE}, (0.0, 0.0))
    cols.flush_due(sink)
    assert sorted(sink.sent) == [("/plots/r/loss", 2), ("/world/fleet/robots", ENTITY_ROWS)]


def _read(path):
    """(rows per entity, {entity: [row's instance list, ...]} of Scalars, static names)."""
    from rerun.chunk import RrdReader

    rows: collections.Counter = collections.Counter()
    scalars: dict[str, list] = collections.defaultdict(list)
    names: dict[str, list] = {}
    for ch in RrdReader(path).stream():
        rb = ch.to_record_batch()
        if ch.is_static:
            if "SeriesLines:names" in rb.schema.names:
                names[ch.entity_path] = rb.column("SeriesLines:names").to_pylist()[-1]
            continue
        rows[ch.entity_path] += ch.num_rows
        if "Scalars:scalars" in rb.schema.names:
            scalars[ch.entity_path] += rb.column("Scalars:scalars").to_pylist()
    return rows, scalars, names


def test_a_robots_series_groups_are_one_entity_each_in_the_file(tmp_path):
    import rerun as rr

    rec = rr.RecordingStream("adp-service", recording_id="groups")
    rec.save(tmp_path / "file.rrd")
    lg = _Logger(rec, ["qbot1"])
    now = time.time()
    for i in range(5):
        lg.add(("msg", "s", controller_state(now + i, seq=i + 1, z=(0.1 * i, 0.2, 0.3)), now))
        lg.add(("msg", "c", command(now + i, seq=i + 1, v=0.5, w=-0.25), now))
        lg.add(("msg", "l", link_stats(now + i, seq=i + 1), now))
    lg.flush()
    rec.flush()
    rec.disconnect()
    rows, scalars, names = _read(tmp_path / "file.rrd")
    p = "/plots/qbot1"
    for group, width in (("error", 3), ("weights", 6), ("cost", 2), ("cmd", 2), ("wheels", 2)):
        assert rows[f"{p}/{group}"] == 5, group
        assert [len(v) for v in scalars[f"{p}/{group}"]] == [width] * 5, group
        assert len(names[f"{p}/{group}"]) == width, group
    assert rows[f"{p}/link/rtt_ms"] == 5 and rows[f"{p}/link/loss"] == 5
    assert [v[0] for v in scalars[f"{p}/error"]] == [0.0, 0.1, 0.2, 0.30000000000000004, 0.4]
    assert scalars[f"{p}/cmd"][0] == [0.5, -0.25]
    assert names[f"{p}/error"] == ["z_x (m)", "z_y (m)", "z_θ (rad)"]
    # no entity per series any more: a chunk per group and flush
    assert not [e for e in rows if e.startswith((f"{p}/error/", f"{p}/weights/", f"{p}/cmd/"))]


def test_rows_still_held_at_a_clean_end_reach_the_file(tmp_path):
    """A robot's low-rate series wait for ENTITY_AGE; the worker's end sends them."""
    import rerun as rr

    cfg = Config()
    robot, key = cfg.robots[0].id, Keys(cfg.prefix).state(cfg.robots[0].id)
    rec = rr.RecordingStream("adp-service", recording_id="held")
    rec.save(tmp_path / "file.rrd")
    mir = mirror_mod._Mirror(cfg, rec, EventLog(tmp_path, "mirror", echo=False), Counters())
    now = time.time()
    for i in range(7):
        payload = m.encode(controller_state(now - 1.0 + 0.1 * i, robot=robot, seq=i + 1))
        mir._intake(key, payload, now)
    mir._flush(due=True)  # a periodic flush: 7 rows, 0.6 s apart, are not due
    assert mir.logger.cols.pending >= 7
    mir.start()
    mir.stop()
    rec.flush()
    rec.disconnect()
    rows, _, _ = _read(tmp_path / "file.rrd")
    assert rows[f"/plots/{robot}/error"] == 7 and rows[f"/plots/{robot}/latency/controller_ms"] == 7
    assert mir.logger.cols.pending == 0


def _frame(t: float, ids: list[str], valid: list[bool] | None = None) -> m.PoseFrame:
    n = len(ids)
    return m.PoseFrame(
        schema=1, robot="sim", seq=1, stamp=t, frame=1, capture_time=t, ids=ids,
        x=[float(i) for i in range(n)], y=[0.0] * n, theta=[0.0] * n,
        valid=[True] * n if valid is None else valid,
    )  # fmt: skip


def _ref(t: float, robot: str, x: float) -> m.Reference:
    return m.Reference(
        schema=1, robot=robot, seq=1, stamp=t, t=0.0, x=x, y=0.0, theta=0.0, v=0.0, w=0.0
    )


def test_a_frames_references_follow_its_bodies_and_their_newest_references(tmp_path):
    """The fleet's reference row (live; the file has each robot's own): the framed robots that
    have one, in frame order; restyled when the bodies or the robots with references change."""
    import rerun as rr
    from rerun.chunk import RrdReader

    rec = rr.RecordingStream("adp-service", recording_id="refs")
    rec.save(tmp_path / "file.rrd")
    live = rr.RecordingStream("adp-service", recording_id="refs")
    live.save(tmp_path / "live.rrd")
    lg = _Logger(rec, ["a", "b", "c"], live, 1000.0)
    t = time.time()
    lg.add(("msg", "f", _frame(t, ["a", "b", "c"]), t))  # no references yet: no row
    lg.add(("msg", "r", _ref(t, "c", 3.0), t))
    lg.add(("msg", "f", _frame(t + 0.01, ["a", "b", "c"]), t))  # c only
    lg.add(("msg", "r", _ref(t, "a", 1.0), t))
    lg.add(("msg", "r", _ref(t, "c", 3.5), t))
    lg.add(("msg", "f", _frame(t + 0.02, ["a", "b", "c"]), t))  # a and c, c's newest
    lg.add(("msg", "f", _frame(t + 0.03, ["c", "b", "a"]), t))  # other order: c, a
    lg.add(("msg", "f", _frame(t + 0.04, ["a", "b", "c"], [True, True, False]), t))  # a
    lg.add(("msg", "r", _ref(t, "zz", 9.0), t))  # a robot not in the config: a place of its own
    lg.add(("msg", "f", _frame(t + 0.05, ["zz", "a"]), t))
    lg.flush()
    lg.flush_live()
    for stream in (rec, live):
        stream.flush()
        stream.disconnect()
    assert "/world/fleet/reference" not in _read(tmp_path / "file.rrd")[0]
    rows, styles = [], []
    for ch in RrdReader(tmp_path / "live.rrd").stream():
        if ch.entity_path != "/world/fleet/reference":
            continue
        rb = ch.to_record_batch()
        if ch.is_static:
            styles += rb.column("Points2D:colors").to_pylist()
        else:
            rows += [[p[0] for p in r] for r in rb.column("Points2D:positions").to_pylist()]
    assert rows == [[3.0], [1.0, 3.5], [3.5, 1.0], [1.0], [9.0, 1.0]]
    assert [len(c) for c in styles] == [1, 2, 2, 1, 2]  # one style per change of who has one
    assert styles[1] == list(reversed(styles[2]))


def test_rows_grown_past_their_first_buffers_come_out_as_they_went_in(tmp_path):
    """Every kind of row, through buffers that double several times, read back from a file:
    the times, values and instance counts as added, variable-width rows included."""
    import rerun as rr
    from rerun.chunk import RrdReader

    rec = rr.RecordingStream("adp-service", recording_id="rows")
    rec.save(tmp_path / "file.rrd")
    cols = _Columns()
    n = 100  # past _FIRST_ROWS (16): three doublings
    want: dict[str, list] = collections.defaultdict(list)
    for i in range(n):
        t = T0 + i * 0.01
        times = {"stamp": t, "trajectory_time": 0.5 * i}
        cols.add("/a/scalar", "scalar", times, 0.25 * i)
        cols.add("/a/point", "point", times, (i, -i))
        cols.add("/a/arrow", "arrow", times, (i, 1.0, 2.0, 3.0))
        width = 1 + i % 4  # a row of 1 to 4 instances
        cols.add("/a/scalars", "scalars", times, tuple(float(i + k) for k in range(width)))
        pts = [(float(i), float(k)) for k in range(width)]
        cols.add("/a/points", "points", times, np.array(pts))
        cols.add("/a/log", "text", {"stamp": t}, (f"line {i}", "WARN"))
        want["/a/scalars"].append([float(i + k) for k in range(width)])
        want["/a/points"].append([list(p) for p in pts])
    assert cols.pending == 6 * n
    cols.flush(rec)
    rec.flush()
    rec.disconnect()
    got: dict[str, dict] = {}
    for ch in RrdReader(tmp_path / "file.rrd").stream():
        if ch.is_static or not ch.entity_path.startswith("/a/"):
            continue
        rb = ch.to_record_batch()
        got[ch.entity_path] = {
            c: rb.column(c).cast("int64").to_pylist()  # ns
            if c in ("stamp", "trajectory_time")
            else rb.column(c).to_pylist()
            for c in rb.schema.names
        }
    stamps = [T0 + i * 0.01 for i in range(n)]
    for path, cols_ in got.items():
        assert [s / 1e9 for s in cols_["stamp"]] == pytest.approx(stamps, abs=1e-6), path
    assert [v for (v,) in got["/a/scalar"]["Scalars:scalars"]] == [0.25 * i for i in range(n)]
    assert got["/a/point"]["Points2D:positions"] == [[[float(i), float(-i)]] for i in range(n)]
    assert got["/a/arrow"]["Arrows2D:origins"][7] == [[7.0, 1.0]]
    assert got["/a/arrow"]["Arrows2D:vectors"][7] == [[2.0, 3.0]]
    assert got["/a/scalars"]["Scalars:scalars"] == want["/a/scalars"]
    assert got["/a/points"]["Points2D:positions"] == want["/a/points"]
    assert got["/a/log"]["TextLog:text"] == [[f"line {i}"] for i in range(n)]
    assert [d / 1e9 for d in got["/a/scalar"]["trajectory_time"]] == [0.5 * i for i in range(n)]


def test_staggered_entities_go_out_spread_over_the_age_not_together():
    """The file's entities of a fleet started together: their first chunks are cut short by
    shares spread over (0, 1], so each flush sends a few of them, and the rows held stay level
    after the first age; without the stagger they all go in one flush and the rows held swing
    from nothing to everything."""
    rate, entities, flush, seconds = 2.0, 120, 5.0, 4 * ENTITY_AGE

    def run(stagger: bool) -> tuple[list[int], list[int]]:
        cols, sink = _Columns(stagger=stagger), _Sink()
        per_flush, held = [], []
        t, next_flush = T0, T0 + flush
        while t < T0 + seconds:
            for e in range(entities):
                cols.add(f"/plots/r{e}/error", "scalars", {"stamp": t}, (0.1, 0.2, 0.3))
            t += 1.0 / rate
            if t >= next_flush:
                before = len(sink.sent)
                cols.flush_due(sink)
                per_flush.append(len(sink.sent) - before)
                held.append(cols.pending)
                next_flush += flush
        return per_flush, held

    sent, held = run(stagger=True)
    steady = held[int(ENTITY_AGE / flush) :]
    assert max(sent) <= entities * flush / ENTITY_AGE * 2  # some 10 a flush, not 120
    assert sum(sent) >= entities * (seconds / ENTITY_AGE - 1)  # each still every ENTITY_AGE
    assert max(steady) < 1.3 * min(steady)  # level
    sent0, held0 = run(stagger=False)
    assert max(sent0) == entities  # all in one flush
    assert min(held0[int(ENTITY_AGE / flush) :]) < 0.1 * max(held0)  # and the swing


def test_the_footer_is_written_at_the_end_and_a_failure_leaves_the_file_as_it_was(tmp_path):
    """The file sink runs without its footer (whose index would grow with every chunk); at the
    end ``rerun rrd optimize`` rewrites the file with it, the same rows, and ``rerun rrd
    verify`` accepts it.  A file it cannot read is left untouched, with the reason."""
    import subprocess
    import sys
    from pathlib import Path

    import rerun as rr

    path = tmp_path / "recording.rrd"
    rec = rr.RecordingStream("adp-service", recording_id="footer")
    rec.save(path, write_footer=False)
    cols = _Columns()
    for i in range(50):
        cols.add("/plots/r/loss", "scalar", {"stamp": T0 + i}, float(i))
        cols.flush(rec)  # 50 chunks of a row each
    rec.flush()
    rec.disconnect()
    cli = str(Path(sys.executable).with_name("rerun"))

    def verify(p):
        return subprocess.run([cli, "rrd", "verify", str(p)], capture_output=True, timeout=60)

    assert verify(path).returncode != 0  # no footer yet
    assert mirror_mod._write_footer(path) is None
    assert verify(path).returncode == 0
    assert not path.with_name("recording.rrd.part").exists()
    rows, scalars, _ = _read(path)
    assert rows["/plots/r/loss"] == 50
    assert [v for (v,) in scalars["/plots/r/loss"]] == [float(i) for i in range(50)]
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording")
    why = mirror_mod._write_footer(bad)
    assert why is not None and why.startswith("rerun rrd optimize failed")
    assert bad.read_bytes() == b"not a recording"
    assert not bad.with_name("bad.rrd.part").exists()
