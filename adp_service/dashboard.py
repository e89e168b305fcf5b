"""The Rerun dashboards of the lab: entity paths, series styling and blueprints.

The layout follows the panels of the paper's Fig. 3: (a) the x-y plane with
robot, reference, robot trail and reference path, (b) the tracking errors
z_x, z_y, z_theta, (c) the critic weights W1..W6, (d) the commands v, w,
plus wheel speeds, running costs, the wireless link's round trip and loss,
the controller's latency and a text log of events.

Both the live mirror (:mod:`adp_service.mirror`) and the offline
reproduction (:mod:`adp_service.recording`) log to these paths; ``{robot}``
is the robot id in the lab and the controller name (``bc``, ``adp_uub``,
``adp_fxt``) in a reproduction.

=============================================  ============  =======================================
Entity path                                    Archetype     Source
=============================================  ============  =======================================
``/world/{robot}/robot``                       Points2D      Pose x, y (sim: SimResult.pose)
``/world/{robot}/heading``                     Arrows2D      Pose theta, an arrow of 0.15 m
``/world/{robot}/trail``                       Points2D      Pose x, y; shown with all history (lab)
``/world/{robot}/reference``                   Points2D      Reference x, y (sim: SimResult.ref)
``/world/{robot}/reference_path``              Points2D      Reference x, y; all history (lab)
``/world/{robot}/path``                        LineStrips2D  whole robot path, static (reproduction)
``/world/{robot}/reference_strip``             LineStrips2D  whole reference, static (reproduction)
``/plots/{robot}/error``                       Scalars       ControllerState.z: z_x, z_y, z_theta
                                                             (m, m, rad)
``/plots/{robot}/weights``                     Scalars       ControllerState.W: W1 .. Wn
``/plots/{robot}/cmd``                         Scalars       WheelCommand v (m/s), w (rad/s)
``/plots/{robot}/wheels``                      Scalars       WheelCommand w_left, w_right (rad/s)
``/plots/{robot}/cost``                        Scalars       ControllerState Jc, Je
``/plots/{robot}/link/rtt_ms``                 Scalars       LinkStats round trip last, p50, p99, ms
``/plots/{robot}/link/loss``                   Scalars       LinkStats loss, fraction 0..1
``/plots/{robot}/latency/controller_ms``       Scalars       ControllerState.latency_ms
``/plots/{robot}/latency/pose_to_cmd_ms``      Scalars       WheelCommand stamp - pose_time, ms
``/world/fleet/{robots,heading,trail}``        Points2D ...  PoseFrame: a row per frame, an instance
                                                             per valid body (labels, colours: id)
``/world/fleet/{reference,reference_path}``    Points2D      each framed robot's newest Reference,
                                                             one row per PoseFrame (live only)
``/plots/fleet/{v,w}/{bridge}``                Scalars       CommandFrame v, w: instance per robot
``/plots/fleet/latency_ms/{bridge}``           Scalars       CommandFrame stamp - pose_time, ms
``/plots/fleet/stopped/{bridge}``              Scalars       CommandFrame: robots told to stop
``/log/{node}``                                TextLog       Event messages of each node
``/log/presence``                              TextLog       liveliness: "bridge joined", ...
``/log/mirror``                                TextLog       the mirror's own lines: start, rejects
``/info``                                      TextDocument  reproduction summary (offline only)
=============================================  ============  =======================================

The groups of series (:data:`LIVE_GROUPS`: errors, weights, commands, wheels, costs, round
trips) are one entity each in the lab's recording and live stream, ``/plots/{robot}/{group}``,
an instance per series in the order listed (named by its ``SeriesLines``); a reproduction
writes one entity per series (``/plots/{controller}/error/z_x``, ``.../weights/W1``,
``.../cmd/v``, ``.../cost/Jc``).  Either way a plot's origin is ``/plots/{robot}/{group}``.

A fleet's frames go to the ``fleet`` entities as one row per frame (columnar), whatever the
number of robots; the lab blueprint gives per-robot panels (tabs) only to the robots picked
(``mirror.panels``; by default all of up to :data:`MAX_PANEL_ROBOTS` robots, else the first),
and the x-y plane shows every robot and its reference.

Timelines: ``stamp`` (every message's send time, Unix s), ``capture_time``
(Pose capture time), ``trajectory_time`` (Reference.t, ControllerState.t, s)
in the lab; ``sim_time`` (s) in a reproduction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "APP_ID",
    "CONTROLLERS",
    "TIMELINE_STAMP",
    "TIMELINE_CAPTURE",
    "TIMELINE_TRAJECTORY",
    "TIMELINE_SIM",
    "ERROR_NAMES",
    "CMD_NAMES",
    "WHEEL_NAMES",
    "COST_NAMES",
    "RTT_NAMES",
    "HEADING_LENGTH",
    "LOG_ROOT",
    "RobotPaths",
    "FleetPaths",
    "FLEET",
    "MAX_PANEL_ROBOTS",
    "panel_robots",
    "fleet_styles",
    "fleet_reference_styles",
    "fleet_cmd_styles",
    "log_path",
    "robot_color",
    "series_styles",
    "live_series_styles",
    "live_slow",
    "SECONDARY_GROUPS",
    "LIVE_GROUPS",
    "world_styles",
    "lab_blueprint",
    "LIVE_WINDOW_S",
    "reproduction_blueprint",
]

APP_ID = "adp-service"
"""Rerun application id of every recording the project writes."""

CONTROLLERS: tuple[str, ...] = ("bc", "adp_uub", "adp_fxt")
"""The three laws of a reproduction, in the paper's order."""

TIMELINE_STAMP = "stamp"
TIMELINE_CAPTURE = "capture_time"
TIMELINE_TRAJECTORY = "trajectory_time"
TIMELINE_SIM = "sim_time"

ERROR_NAMES: tuple[str, ...] = ("z_x", "z_y", "z_theta")
CMD_NAMES: tuple[str, ...] = ("v", "w")
WHEEL_NAMES: tuple[str, ...] = ("left", "right")
COST_NAMES: tuple[str, ...] = ("Jc", "Je")
RTT_NAMES: tuple[str, ...] = ("last", "p50", "p99")
HEADING_LENGTH = 0.15
"""Length of the heading arrow, m."""
LOG_ROOT = "/log"

_TAB10 = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
"""matplotlib's ``tab10`` palette."""
_ROBOT_COLORS = tuple(_TAB10[i] for i in (0, 3, 2, 1, 4, 5))  # blue, red, green first
_WEIGHT_COLORS = _TAB10
_AXIS_COLORS = ((220, 50, 47), (38, 139, 210), (133, 153, 0))
_REFERENCE_COLOR = (120, 120, 120)
_LABELS = {
    "z_x": "z_x (m)",
    "z_y": "z_y (m)",
    "z_theta": "z_θ (rad)",
    "v": "v (m/s)",
    "w": "ω (rad/s)",
    "left": "wheel left (rad/s)",
    "right": "wheel right (rad/s)",
    "Jc": "J_c",
    "Je": "J_e",
}


def _world_leaf(leaf: str) -> property:
    """A read-only attribute: the object's ``world(leaf)`` path (``/world/{robot}/{leaf}``)."""
    return property(lambda self: self.world(leaf), doc=f"The ``{leaf}`` entity of the x-y plane.")


def _plot_leaf(group: str, name: str) -> property:
    """A read-only attribute: the object's ``plot(group, name)`` path."""
    return property(lambda self: self.plot(group, name), doc=f"The ``{group}/{name}`` series.")


class _WorldLeaves:
    """The x-y plane's entities a robot and a fleet both have; ``world(leaf)`` gives a path."""

    heading = _world_leaf("heading")
    trail = _world_leaf("trail")
    reference = _world_leaf("reference")
    reference_path = _world_leaf("reference_path")


@dataclass(frozen=True)
class RobotPaths(_WorldLeaves):
    """Every entity path of one robot (or one controller in a reproduction)."""

    robot: str

    def world(self, leaf: str) -> str:
        """``/world/{robot}/{leaf}``."""
        return f"/world/{self.robot}/{leaf}"

    def plot(self, group: str, name: str) -> str:
        """``/plots/{robot}/{group}/{name}``."""
        return f"/plots/{self.robot}/{group}/{name}"

    def group(self, group: str) -> str:
        """``/plots/{robot}/{group}``, the origin of one time-series view."""
        return f"/plots/{self.robot}/{group}"

    robot_point = _world_leaf("robot")
    path_strip = _world_leaf("path")
    reference_strip = _world_leaf("reference_strip")

    def error(self, i: int) -> str:
        """Path of z_x, z_y or z_theta (i = 0, 1, 2)."""
        return self.plot("error", ERROR_NAMES[i])

    def weight(self, i: int) -> str:
        """Path of critic weight W{i+1} (i counts from 0)."""
        return self.plot("weights", f"W{i + 1}")

    def cmd(self, i: int) -> str:
        """Path of v (i = 0) or w (i = 1)."""
        return self.plot("cmd", CMD_NAMES[i])

    def wheel(self, i: int) -> str:
        """Path of the left (i = 0) or right (i = 1) wheel speed."""
        return self.plot("wheels", WHEEL_NAMES[i])

    def cost(self, i: int) -> str:
        """Path of Jc (i = 0) or Je (i = 1)."""
        return self.plot("cost", COST_NAMES[i])

    def rtt(self, i: int) -> str:
        """Path of the last, median or 99th-percentile round trip (i = 0, 1, 2)."""
        return self.plot("link", f"rtt_ms/{RTT_NAMES[i]}")

    loss = _plot_leaf("link", "loss")
    latency_controller = _plot_leaf("latency", "controller_ms")
    latency_pose_to_cmd = _plot_leaf("latency", "pose_to_cmd_ms")


FLEET = "fleet"
"""The path part of a fleet's columnar entities (``/world/fleet/..``, ``/plots/fleet/..``)."""

MAX_PANEL_ROBOTS = 4
"""Robots that get a tab of panels by default; a larger fleet gets one (its first robot)."""


@dataclass(frozen=True)
class FleetPaths(_WorldLeaves):
    """The columnar entities of a fleet: one row per frame, one instance per robot."""

    def world(self, leaf: str) -> str:
        """``/world/fleet/{leaf}``."""
        return f"/world/{FLEET}/{leaf}"

    robots = _world_leaf("robots")

    def plot(self, quantity: str, bridge: str | None = None) -> str:
        """``/plots/fleet/{quantity}[/{bridge}]``: the bridges' command frames, a view's origin
        without ``bridge``."""
        base = f"/plots/{FLEET}/{quantity}"
        return base if bridge is None else f"{base}/{bridge}"

    def cmd(self, i: int, bridge: str | None = None) -> str:
        """v (i = 0) or w (i = 1) of every robot of one bridge, an instance per robot."""
        return self.plot(CMD_NAMES[i], bridge)

    def latency(self, bridge: str | None = None) -> str:
        return self.plot("latency_ms", bridge)

    def stopped(self, bridge: str | None = None) -> str:
        return self.plot("stopped", bridge)


def panel_robots(robots: Sequence[str], panels: Sequence[str] | None = None) -> list[str]:
    """The robots that get a tab of per-robot panels: ``panels`` (those of them in ``robots``,
    in their order) or, by default, every robot of up to :data:`MAX_PANEL_ROBOTS`, else the
    first."""
    if panels is not None:
        want = set(panels)
        return [r for r in robots if r in want]
    robots = list(robots)
    return robots if len(robots) <= MAX_PANEL_ROBOTS else robots[:1]


def log_path(node: str) -> str:
    """Text-log entity of a node's events, ``/log/{node}`` (the name is escaped)."""
    import rerun as rr

    return f"{LOG_ROOT}/{rr.escape_entity_path_part(node)}"


def robot_color(index: int) -> tuple[int, int, int]:
    """The colour (RGB 0..255) of the index-th robot or controller."""
    return _ROBOT_COLORS[index % len(_ROBOT_COLORS)]


def _lines(name: str, color, width: float = 1.5):
    import rerun as rr

    return rr.SeriesLines(names=name, colors=[color], widths=width)


def series_styles(robot: str, n_weights: int = 6) -> list[tuple[str, object]]:
    """Static ``SeriesLines`` (name, colour) of every time series of one robot.

    Parameters
    ----------
    robot : str
        Robot id or controller name.
    n_weights : int
        Number of critic weights to style (0 for backstepping).

    Returns
    -------
    list of (str, rerun.SeriesLines)
        Entity path and archetype, to be logged with ``static=True``.
    """
    p = RobotPaths(robot)
    out: list[tuple[str, object]] = []
    out += [(p.error(i), _lines(_LABELS[n], _AXIS_COLORS[i])) for i, n in enumerate(ERROR_NAMES)]
    out += [
        (p.weight(i), _lines(f"W{i + 1}", _WEIGHT_COLORS[i % len(_WEIGHT_COLORS)]))
        for i in range(n_weights)
    ]
    out += [(p.cmd(i), _lines(_LABELS[n], _AXIS_COLORS[i])) for i, n in enumerate(CMD_NAMES)]
    out += [(p.wheel(i), _lines(_LABELS[n], _AXIS_COLORS[i])) for i, n in enumerate(WHEEL_NAMES)]
    out += [(p.cost(i), _lines(_LABELS[n], _AXIS_COLORS[i])) for i, n in enumerate(COST_NAMES)]
    out += [(p.rtt(i), _lines(f"RTT {n} (ms)", _AXIS_COLORS[i])) for i, n in enumerate(RTT_NAMES)]
    out.append((p.loss, _lines("loss (fraction)", _AXIS_COLORS[0])))
    out.append((p.latency_controller, _lines("pose to command, controller (ms)", _AXIS_COLORS[0])))
    out.append((p.latency_pose_to_cmd, _lines("capture to command (ms)", _AXIS_COLORS[1])))
    return out


LIVE_GROUPS: tuple[str, ...] = ("error", "weights", "cmd", "wheels", "cost", "link/rtt_ms")
"""Series groups the mirror logs as one entity each, ``/plots/{robot}/{group}``, one scalar
instance per series, in the file and live: a chunk per group and send instead of one per
series.  The web viewer's ingestion is limited by chunks (some 10 ms of them per frame), and
the file's index keeps an entry per chunk in memory until its footer is written."""


def live_series_styles(robot: str, n_weights: int = 6) -> list[tuple[str, object]]:
    """Static ``SeriesLines`` of the mirror's grouped entities (see :data:`LIVE_GROUPS`), in the
    file and live: one archetype per group with a name and colour per instance."""
    import rerun as rr

    p = RobotPaths(robot)
    groups = {
        "error": [(_LABELS[n], _AXIS_COLORS[i]) for i, n in enumerate(ERROR_NAMES)],
        "weights": [
            (f"W{i + 1}", _WEIGHT_COLORS[i % len(_WEIGHT_COLORS)]) for i in range(n_weights)
        ],
        "cmd": [(_LABELS[n], _AXIS_COLORS[i]) for i, n in enumerate(CMD_NAMES)],
        "wheels": [(_LABELS[n], _AXIS_COLORS[i]) for i, n in enumerate(WHEEL_NAMES)],
        "cost": [(_LABELS[n], _AXIS_COLORS[i]) for i, n in enumerate(COST_NAMES)],
        "link/rtt_ms": [(f"RTT {n} (ms)", _AXIS_COLORS[i]) for i, n in enumerate(RTT_NAMES)],
    }
    return [
        (
            p.group(g),
            rr.SeriesLines(
                names=[n for n, _ in v], colors=[c for _, c in v], widths=[1.5] * len(v)
            ),
        )
        for g, v in groups.items()
        if v
    ]


def world_styles(robot: str, index: int) -> list[tuple[str, object]]:
    """Static point sizes, colours and labels of one robot's x-y entities.

    Parameters
    ----------
    robot : str
        Robot id or controller name.
    index : int
        Position of the robot in the lab (picks its colour).

    Returns
    -------
    list of (str, archetype)
        Entity path and archetype, to be logged with ``static=True``.
    """
    import rerun as rr

    p = RobotPaths(robot)
    c = robot_color(index)
    faded = tuple(int(0.5 * v + 0.5 * r) for v, r in zip(c, _REFERENCE_COLOR))
    return [
        (
            p.robot_point,
            rr.Points2D.from_fields(radii=0.04, colors=[c], labels=[robot], show_labels=True),
        ),
        (p.heading, rr.Arrows2D.from_fields(radii=0.01, colors=[c])),
        (p.trail, rr.Points2D.from_fields(radii=0.006, colors=[c])),
        (p.reference, rr.Points2D.from_fields(radii=0.03, colors=[faded])),
        (p.reference_path, rr.Points2D.from_fields(radii=0.004, colors=[faded])),
    ]


MAX_FLEET_LABELS = 20
"""A fleet's robots are labelled in the x-y plane up to this many."""


def _faded(c):
    return tuple(int(0.5 * v + 0.5 * r) for v, r in zip(c, _REFERENCE_COLOR))


def fleet_styles(ids: Sequence[str], indexes: Sequence[int]) -> list[tuple[str, object]]:
    """Static labels, colours and sizes of a fleet's pose entities, an instance per id in frame
    order (``indexes``: each robot's place in the lab, which picks its colour)."""
    import rerun as rr

    f = FleetPaths()
    c = [robot_color(i) for i in indexes]
    return [
        (
            f.robots,
            rr.Points2D.from_fields(
                radii=0.04, colors=c, labels=list(ids), show_labels=len(ids) <= MAX_FLEET_LABELS
            ),
        ),
        (f.heading, rr.Arrows2D.from_fields(radii=0.01, colors=c)),
        (f.trail, rr.Points2D.from_fields(radii=0.006, colors=c)),
    ]


def fleet_reference_styles(indexes: Sequence[int]) -> list[tuple[str, object]]:
    """Static colours of a fleet's reference entities, an instance per robot."""
    import rerun as rr

    f = FleetPaths()
    c = [_faded(robot_color(i)) for i in indexes]
    return [
        (f.reference, rr.Points2D.from_fields(radii=0.03, colors=c)),
        (f.reference_path, rr.Points2D.from_fields(radii=0.004, colors=c)),
    ]


def fleet_cmd_styles(bridge: str, ids: Sequence[str], indexes: Sequence[int]):
    """Static series names (robot ids) and colours of one bridge's v and w, and its latency and
    stop count."""
    f = FleetPaths()
    c = [robot_color(i) for i in indexes]
    out = [
        (f.cmd(i, bridge), _named_lines([f"{r} {n}" for r in ids], c))
        for i, n in enumerate(CMD_NAMES)
    ]
    out.append((f.latency(bridge), _lines(f"{bridge} (ms)", _AXIS_COLORS[0])))
    out.append((f.stopped(bridge), _lines(f"{bridge} stopped", _AXIS_COLORS[1])))
    return out


def _named_lines(names: list[str], colors):
    import rerun as rr

    return rr.SeriesLines(names=names, colors=colors, widths=[1.0] * len(names))


LAB_TIMELINES: tuple[str, ...] = (TIMELINE_STAMP, TIMELINE_CAPTURE, TIMELINE_TRAJECTORY)
"""The lab's timelines, the ones a view's visible time range is given for."""

LIVE_WINDOW_S = 20.0
"""Seconds of history the live dashboard draws: its plots show the last 20 s before the time
cursor, the x-y plane's trails the same (a lap of the paper's circle takes 15.7 s).  The web
viewer without a GPU redraws every plot each frame, so a plot of the whole run costs more
every second; a bounded window keeps a frame's cost flat.  The ``.rrd`` keeps the full
views."""


def _ranges(timelines: Sequence[str], window_s: float | None = None) -> list:
    """Visible time ranges, one per timeline, up to the time cursor: everything (``window_s``
    None) or the last ``window_s`` seconds."""
    import rerun.blueprint as rrb

    start = (
        rrb.TimeRangeBoundary.infinite()
        if window_s is None
        else rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s)
    )
    end = rrb.TimeRangeBoundary.cursor_relative()
    return [rrb.VisibleTimeRange(t, start=start, end=end) for t in timelines]


def _xy_view(robots: Sequence[str], timelines: Sequence[str], window_s: float | None = None):
    import rerun.blueprint as rrb

    history = rrb.VisibleTimeRanges(_ranges(timelines, window_s))
    overrides = {}
    for r in robots:
        p = RobotPaths(r)
        overrides[p.trail] = history
        overrides[p.reference_path] = history
    overrides[FleetPaths().trail] = history
    overrides[FleetPaths().reference_path] = history
    return rrb.Spatial2DView(name="(a) x-y plane (m)", origin="/world", overrides=overrides)


def _series(name: str, origin: str, window_s: float | None = None):
    """A time-series view of ``origin``: the whole timeline, or the last ``window_s`` s."""
    import rerun.blueprint as rrb

    if window_s is None:
        return rrb.TimeSeriesView(name=name, origin=origin)
    return rrb.TimeSeriesView(
        name=name, origin=origin, time_ranges=_ranges(LAB_TIMELINES, window_s)
    )


SECONDARY_GROUPS: tuple[str, ...] = ("wheels", "link", "latency", "cost")
"""A robot's series groups on its second tab (:func:`_robot_panels`), sent to the live viewer
less often (:func:`live_slow`)."""


def live_slow(path: str) -> bool:
    """Whether the live stream may send ``path`` less often: histories (trails, reference paths),
    the series of a robot's second tab and the fleet's command plots, none of which a person
    reads to the half second.  The web viewer's cost is per chunk taken in (one per entity and
    send), and redrawing a plot whose data changed grows with its history."""
    if path.startswith("/world/"):
        return path.endswith(("/trail", "/reference_path"))
    if path.startswith(f"/plots/{FLEET}/"):
        return True
    if path.startswith("/plots/"):
        parts = path.split("/", 4)
        return len(parts) > 3 and parts[3] in SECONDARY_GROUPS
    return False


def _robot_panels(robot: str, window_s: float | None = None):
    """Two tabs of one robot: the paper's panels (b), (c), (d); and wheel speeds, the link's
    round trip and loss, latencies and costs.

    Only the tab shown is drawn, and the web viewer without a GPU draws a few frames a second
    at best: three plots beside the x-y plane keep it live where eight did not."""
    import rerun.blueprint as rrb

    p = RobotPaths(robot)
    main = rrb.Vertical(
        _series(f"(b) tracking error z — {robot}", p.group("error"), window_s),
        _series(f"(c) critic weights W — {robot}", p.group("weights"), window_s),
        _series(f"(d) commands v, ω — {robot}", p.group("cmd"), window_s),
        name=robot,
    )
    more = rrb.Vertical(
        rrb.Horizontal(
            _series(f"wheel speeds — {robot}", p.group("wheels"), window_s),
            _series(f"cost J_c, J_e — {robot}", p.group("cost"), window_s),
        ),
        rrb.Horizontal(
            _series(f"link RTT — {robot}", p.group("link/rtt_ms"), window_s),
            _series(f"link loss — {robot}", p.loss, window_s),
            _series(f"latency — {robot}", p.group("latency"), window_s),
        ),
        name=f"{robot}: wheels, link, costs",
    )
    return [main, more]


def _fleet_panels(window_s: float | None = None):
    """One tab of every bridge's command frames: v and w of every robot, latency, stops."""
    import rerun.blueprint as rrb

    f = FleetPaths()
    return rrb.Vertical(
        _series("v, every robot (m/s)", f.cmd(0), window_s),
        _series("ω, every robot (rad/s)", f.cmd(1), window_s),
        rrb.Horizontal(
            _series("pose to command, per frame (ms)", f.latency(), window_s),
            _series("robots told to stop", f.stopped(), window_s),
        ),
        name="fleet",
    )


def lab_blueprint(
    robots: list[str], panels: Sequence[str] | None = None, window_s: float | None = None
):
    """The live lab dashboard for the given robot ids.

    Left: (a) the x-y plane with every robot, and the event log below it.
    Right: per picked robot (:func:`panel_robots`) a tab with (b) errors,
    (c) weights and (d) commands, and a tab with wheel speeds, costs, link
    round trip and loss and latencies; for more than one robot a ``fleet`` tab
    of the bridges' command frames.  The time panel starts on the ``stamp``
    timeline.  With ``window_s`` (the live stream's: :data:`LIVE_WINDOW_S`) the plots and
    trails show the last ``window_s`` seconds before the time cursor, else the whole run.

    Parameters
    ----------
    robots : list of str
        Robot ids, in the order of the config (which sets their colours).
    panels : sequence of str, optional
        The robots that get a tab (default: see :func:`panel_robots`).
    window_s : float, optional
        Seconds of history drawn (default: all of it).

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    if not robots:
        raise ValueError("lab_blueprint needs at least one robot")
    left = rrb.Vertical(
        _xy_view(robots, LAB_TIMELINES, window_s),
        rrb.TextLogView(name="events", origin=LOG_ROOT),
        row_shares=[3, 1],
    )
    tabs = [tab for r in panel_robots(robots, panels) for tab in _robot_panels(r, window_s)]
    if len(robots) > 1:
        tabs.append(_fleet_panels(window_s))
    right = rrb.Tabs(*tabs, active_tab=0) if tabs else rrb.TextLogView(name="no panels")
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE_STAMP),
    )


def reproduction_blueprint(
    controllers: Sequence[str] = CONTROLLERS, weighted: Sequence[str] | None = None
):
    """The dashboard of an offline reproduction: one column of panels per controller.

    Parameters
    ----------
    controllers : sequence of str
        Controller names, one column each (default: bc, adp_uub, adp_fxt).
    weighted : sequence of str, optional
        Controllers that have critic weights (default: all but ``bc``).

    Returns
    -------
    rerun.blueprint.Blueprint
        (a) x-y plane and the run summary on the left; (b) errors,
        (c) weights, (d) inputs and the costs as rows on the right; the time
        panel on ``sim_time``.
    """
    import rerun.blueprint as rrb

    controllers = list(controllers)
    if not controllers:
        raise ValueError("reproduction_blueprint needs at least one controller")
    weighted = [c for c in controllers if c != "bc"] if weighted is None else list(weighted)

    def row(label, group, names):
        return rrb.Horizontal(
            *[_series(f"{label} — {c}", RobotPaths(c).group(group)) for c in names]
        )

    rows = [row("(b) tracking error z", "error", controllers)]
    if weighted:
        rows.append(row("(c) critic weights W", "weights", weighted))
    rows += [row("(d) inputs v, ω", "cmd", controllers), row("cost J_c, J_e", "cost", controllers)]
    left = rrb.Vertical(
        rrb.Spatial2DView(name="(a) x-y plane (m)", origin="/world"),
        rrb.TextDocumentView(name="run", origin="/info"),
        row_shares=[4, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*rows), column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE_SIM),
    )
