"""Offline Rerun recordings of simulation runs (the paper's reproduction).

:func:`write_reproduction` writes one ``.rrd`` holding every controller's
closed-loop run of one scenario on a ``sim_time`` timeline, with the
reproduction blueprint of :mod:`adp_service.dashboard`.  Whole arrays go out
with ``send_columns`` (about 0.2 µs a row), so three runs of 6000 samples
take a few tens of milliseconds.  Entity paths are listed in
:mod:`adp_service.dashboard`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .core.sim import SimResult
from .dashboard import (
    APP_ID,
    HEADING_LENGTH,
    TIMELINE_SIM,
    RobotPaths,
    reproduction_blueprint,
    robot_color,
    series_styles,
    world_styles,
)

__all__ = ["write_reproduction"]


def write_reproduction(
    path: str | Path,
    scenario: str,
    results: list[SimResult],
    recording_id: str | None = None,
) -> Path:
    """Write the simulation runs of one scenario to an ``.rrd`` file.

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` to write (overwritten; its folder is created).
    scenario : str
        Scenario name, shown in the run summary and used in the default id.
    results : list of SimResult
        One run per controller (``result.controller`` is ``bc``, ``adp_uub``
        or ``adp_fxt``); times in s, poses in m and rad, inputs in m/s and rad/s.
    recording_id : str, optional
        Rerun recording id; default ``reproduction-{scenario}``.

    Returns
    -------
    Path
        The file written, complete with its footer.

    Raises
    ------
    ValueError
        No results, two results for one controller, or arrays of unequal length.
    """
    import rerun as rr

    path = Path(path)
    controllers = [r.controller for r in results]
    if not results:
        raise ValueError("write_reproduction needs at least one SimResult")
    if len(set(controllers)) != len(controllers):
        raise ValueError(f"one run per controller, got {controllers}")
    for r in results:
        _check_shapes(r)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id or f"reproduction-{scenario}")
    rec.save(path)
    try:
        weighted = [r.controller for r in results if r.W.shape[1] > 0]
        rec.send_blueprint(reproduction_blueprint(controllers, weighted))
        rec.log(
            "/info",
            rr.TextDocument(_summary(scenario, results), media_type="text/markdown"),
            static=True,
        )
        for i, r in enumerate(results):
            _log_run(rec, r, i)
        rec.flush()
    finally:
        rec.disconnect()
    return path


def _check_shapes(r: SimResult) -> None:
    n = len(r.t)
    shapes = {"pose": (n, 3), "ref": (n, 3), "z": (n, 3), "u": (n, 2)}
    for name, want in shapes.items():
        got = np.shape(getattr(r, name))
        if got != want:
            raise ValueError(f"{r.controller}: {name} has shape {got}, expected {want}")
    if np.ndim(r.W) != 2 or len(r.W) != n or len(r.Jc) != n or len(r.Je) != n:
        raise ValueError(f"{r.controller}: W, Jc, Je must have {n} rows")


def _summary(scenario: str, results: Sequence[SimResult]) -> str:
    """A markdown table of the runs: samples, horizon, final costs."""
    lines = [
        f"# Reproduction: {scenario}",
        "",
        "| controller | mode | samples | t_end (s) | J_c | J_e | diverged |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        t_end = float(r.t[-1]) if len(r.t) else 0.0
        jc = float(r.Jc[-1]) if len(r.Jc) else 0.0
        je = float(r.Je[-1]) if len(r.Je) else 0.0
        lines.append(
            f"| {r.controller} | {r.mode} | {len(r.t)} | {t_end:.2f} | {jc:.4g} | {je:.4g} | "
            f"{r.diverged} |"
        )
    return "\n".join(lines) + "\n"


def _log_run(rec, r: SimResult, index: int) -> None:
    """Static styling and every column of one run."""
    import rerun as rr

    p = RobotPaths(r.controller)
    styles = series_styles(r.controller, r.W.shape[1]) + world_styles(r.controller, index)
    live_only = {
        p.trail,
        p.reference_path,
        p.rtt(0),
        p.rtt(1),
        p.rtt(2),
        p.loss,
        p.latency_controller,
        p.latency_pose_to_cmd,
    } | {p.wheel(i) for i in range(2)}
    for entity, arch in styles:
        if entity not in live_only:
            rec.log(entity, arch, static=True)
    rec.log(
        p.path_strip,
        rr.LineStrips2D([r.pose[:, :2]], radii=0.005, colors=[robot_color(index)]),
        static=True,
    )
    rec.log(
        p.reference_strip,
        rr.LineStrips2D([r.ref[:, :2]], radii=0.003, colors=[(120, 120, 120)]),
        static=True,
    )
    if not len(r.t):
        return
    times = [rr.TimeColumn(TIMELINE_SIM, duration=np.asarray(r.t, dtype=np.float64))]

    def scalars(entity: str, values) -> None:
        rec.send_columns(
            entity,
            indexes=times,
            columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)),
        )

    rec.send_columns(
        p.robot_point, indexes=times, columns=rr.Points2D.columns(positions=r.pose[:, :2])
    )
    heading = HEADING_LENGTH * np.column_stack((np.cos(r.pose[:, 2]), np.sin(r.pose[:, 2])))
    rec.send_columns(
        p.heading,
        indexes=times,
        columns=rr.Arrows2D.columns(origins=r.pose[:, :2], vectors=heading),
    )
    rec.send_columns(
        p.reference, indexes=times, columns=rr.Points2D.columns(positions=r.ref[:, :2])
    )
    for i in range(3):
        scalars(p.error(i), r.z[:, i])
    for i in range(r.W.shape[1]):
        scalars(p.weight(i), r.W[:, i])
    for i in range(2):
        scalars(p.cmd(i), r.u[:, i])
    scalars(p.cost(0), r.Jc)
    scalars(p.cost(1), r.Je)
