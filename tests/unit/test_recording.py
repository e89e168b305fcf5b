"""The offline reproduction recording, read back with rerun.chunk.RrdReader."""

from __future__ import annotations

import collections
import time

import numpy as np
import pytest

from adp_service import dashboard
from adp_service.core.sim import SimResult
from adp_service.recording import write_reproduction

rerun_chunk = pytest.importorskip("rerun.chunk")

N = 50
DT = 0.01


def _result(controller: str, n_weights: int, n: int = N, seed: int = 0) -> SimResult:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    ref = np.column_stack((np.cos(t), np.sin(t), t + np.pi / 2))
    pose = ref + rng.normal(0.0, 0.01, size=(n, 3))
    return SimResult(
        controller=controller,
        mode="sampled",
        t=t,
        pose=pose,
        ref=ref,
        z=rng.normal(0.0, 0.1, size=(n, 3)),
        u=rng.normal(0.0, 0.3, size=(n, 2)),
        W=rng.normal(1.0, 0.1, size=(n, n_weights)),
        Jc=np.cumsum(rng.random(n)),
        Je=np.cumsum(rng.random(n)),
        R=(2.0, 2.0),
        Q=(10.0, 10.0, 10.0),
    )


@pytest.fixture
def runs() -> list[SimResult]:
    return [_result("bc", 0, seed=1), _result("adp_uub", 6, seed=2), _result("adp_fxt", 6, seed=3)]


def _rows(reader) -> collections.Counter:
    rows: collections.Counter = collections.Counter()
    for ch in reader.stream():
        rows[ch.entity_path] += 0 if ch.is_static else ch.num_rows
    return +rows


def _static_paths(reader) -> set[str]:
    return {ch.entity_path for ch in reader.stream() if ch.is_static}


def _first_chunk(reader, path: str):
    return next(c for c in reader.stream() if c.entity_path == path and not c.is_static)


def test_recording_id_blueprint_and_rows(tmp_path, runs):
    out = write_reproduction(
        tmp_path / "sub" / "repro.rrd", "paper-sim", runs, recording_id="repro-1"
    )
    rd = rerun_chunk.RrdReader(out)
    assert [r.recording_id for r in rd.recordings()] == ["repro-1"]
    assert len(rd.blueprints()) == 1
    rows = _rows(rd)
    for r in runs:
        p = dashboard.RobotPaths(r.controller)
        expected = [
            p.robot_point,
            p.heading,
            p.reference,
            *(p.error(i) for i in range(3)),
            *(p.cmd(i) for i in range(2)),
            p.cost(0),
            p.cost(1),
            *(p.weight(i) for i in range(r.W.shape[1])),
        ]
        for path in expected:
            assert rows[path] == N, path
        assert p.path_strip in _static_paths(rd)
        assert p.reference_strip in _static_paths(rd)
    assert not any("/plots/bc/weights" in path for path in rows)
    every = {ch.entity_path for ch in rd.stream()}
    assert not any(path.endswith(("/trail", "/reference_path", "/link/loss")) for path in every)
    assert "/info" in _static_paths(rd)


def test_default_recording_id(tmp_path, runs):
    rd = rerun_chunk.RrdReader(write_reproduction(tmp_path / "r.rrd", "paper-exp", runs[:1]))
    assert [r.recording_id for r in rd.recordings()] == ["reproduction-paper-exp"]


def test_values_and_sim_time_read_back(tmp_path, runs):
    rd = rerun_chunk.RrdReader(write_reproduction(tmp_path / "r.rrd", "paper-sim", runs))
    fxt = runs[2]
    p = dashboard.RobotPaths("adp_fxt")

    rb = _first_chunk(rd, p.error(1)).to_record_batch()
    assert rb.column("Scalars:scalars").to_pylist()[3] == [pytest.approx(fxt.z[3, 1])]
    assert rb.column(dashboard.TIMELINE_SIM)[3].value == round(3 * DT * 1e9)

    rb = _first_chunk(rd, p.weight(5)).to_record_batch()
    assert rb.column("Scalars:scalars").to_pylist()[-1] == [pytest.approx(fxt.W[-1, 5])]

    rb = _first_chunk(rd, p.robot_point).to_record_batch()
    xy = rb.column("Points2D:positions").to_pylist()[7][0]
    assert xy == pytest.approx(fxt.pose[7, :2], rel=1e-6)  # stored as float32


def test_static_series_names(tmp_path, runs):
    rd = rerun_chunk.RrdReader(write_reproduction(tmp_path / "r.rrd", "paper-sim", runs))
    path = dashboard.RobotPaths("adp_uub").weight(0)
    ch = next(c for c in rd.stream() if c.entity_path == path and c.is_static)
    assert ch.to_record_batch().column("SeriesLines:names").to_pylist() == [["W1"]]


def test_three_long_runs_are_fast(tmp_path):
    import rerun  # noqa: F401  (exclude the one-off import from the timing)

    runs = [
        _result(c, nw, n=6000, seed=i)
        for i, (c, nw) in enumerate((("bc", 0), ("adp_uub", 6), ("adp_fxt", 6)))
    ]
    t0 = time.perf_counter()
    out = write_reproduction(tmp_path / "long.rrd", "paper-sim", runs)
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.5, f"write_reproduction took {elapsed:.3f} s"
    assert _rows(rerun_chunk.RrdReader(out))["/plots/adp_fxt/error/z_x"] == 6000


@pytest.mark.parametrize(
    "bad, match",
    [
        ([], "at least one"),
        ("dup", "one run per controller"),
        ("shape", "pose has shape"),
    ],
)
def test_bad_input_is_refused(tmp_path, runs, bad, match):
    if bad == "dup":
        bad = [runs[1], runs[1]]
    elif bad == "shape":
        r = runs[0]
        r.pose = r.pose[:-1]
        bad = [r]
    with pytest.raises(ValueError, match=match):
        write_reproduction(tmp_path / "x.rrd", "paper-sim", bad)
    assert not (tmp_path / "x.rrd").exists()


def _blueprint_strings(reader, suffix: str) -> set[str]:
    """Every string in blueprint columns whose name ends with ``suffix`` (display names,
    timeline)."""
    out: set[str] = set()
    for ch in reader.stream(store=reader.blueprints()[0]):
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            if name.endswith(suffix):
                out |= {v for row in rb.column(name).to_pylist() for v in (row or [])}
    return out


def _blueprint_paths(reader) -> set[str]:
    return {ch.entity_path for ch in reader.stream(store=reader.blueprints()[0])}


def test_reproduction_blueprint_panels(tmp_path, runs):
    rd = rerun_chunk.RrdReader(write_reproduction(tmp_path / "r.rrd", "paper-sim", runs))
    names = _blueprint_strings(rd, "display_name")
    assert "(a) x-y plane (m)" in names
    for c in dashboard.CONTROLLERS:
        assert f"(b) tracking error z — {c}" in names and f"(d) inputs v, ω — {c}" in names
    assert "(c) critic weights W — adp_fxt" in names and "(c) critic weights W — bc" not in names
    assert _blueprint_strings(rd, "TimePanelBlueprint:timeline") == {dashboard.TIMELINE_SIM}


def test_lab_blueprint_has_a_tab_per_robot_and_trail_overrides(tmp_path):
    import rerun as rr

    rec = rr.RecordingStream(dashboard.APP_ID, recording_id="lab")
    rec.save(tmp_path / "lab.rrd")
    rec.send_blueprint(dashboard.lab_blueprint(["qbot1", "qbot2"]))
    rec.disconnect()
    rd = rerun_chunk.RrdReader(tmp_path / "lab.rrd")
    names = _blueprint_strings(rd, "display_name")
    for robot in ("qbot1", "qbot2"):
        assert robot in names  # the tab
        for panel in (
            "(b) tracking error z",
            "(c) critic weights W",
            "(d) commands v, ω",
            "link RTT",
            "latency",
        ):
            assert f"{panel} — {robot}" in names
        overrides = [p for p in _blueprint_paths(rd) if "/overrides/world/" + robot in p]
        assert any(p.endswith("trail/visualizers") for p in overrides)
        assert any(p.endswith("reference_path/visualizers") for p in overrides)
    assert "events" in names
    assert _blueprint_strings(rd, "TimePanelBlueprint:timeline") == {dashboard.TIMELINE_STAMP}
    with pytest.raises(ValueError):
        dashboard.lab_blueprint([])


def test_public_names():
    import adp_service.recording as mod

    assert mod.__all__ == ["write_reproduction"]
    assert {"lab_blueprint", "reproduction_blueprint", "RobotPaths"} <= set(dashboard.__all__)
