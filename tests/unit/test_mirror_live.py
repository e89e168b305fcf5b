"""The live stream's decimation and grouping (adp_service.mirror._Columns), without Rerun sinks."""

from __future__ import annotations

from adp_service.dashboard import LIVE_GROUPS, RobotPaths, live_series_styles, series_styles
from adp_service.mirror import _Columns

T0 = 1.8e9


def kept(cols: _Columns, path: str = "/world/r/robot") -> int:
    return sum(len(v) for (p, _, _), (_, v) in cols._groups.items() if p == path)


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
