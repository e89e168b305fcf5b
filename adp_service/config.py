"""Typed configuration of the networked lab, decoded from TOML by msgspec.

One file configures every process: the controller, the bridge, the sim
robot and the Rerun mirror each read their own table and the shared ones.
Unknown fields, wrong types and out-of-range values are refused at load with
the path to the field (``Expected `float` > 0.0 - at `$.bridge.cmd_timeout```).

``deploy/sim.toml`` is the embedded default (:data:`DEFAULT_CONFIG_TOML`);
``deploy/lab.toml`` is the starting point for real equipment.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import msgspec

from .core.gains import ADPGains, BCGains, NHGains
from .core.plant import DiffDrive, Limits
from .core.scenarios import SCENARIOS, ParamsError, merge_gains

__all__ = [
    "ConfigError",
    "ZenohConfig",
    "LinkConfig",
    "RobotConfig",
    "ControllerConfig",
    "BridgeConfig",
    "SimConfig",
    "MirrorConfig",
    "MocapConfig",
    "AgentConfig",
    "Config",
    "NODES",
    "load_config",
    "decode_config",
    "default_config_path",
]

Meta = msgspec.Meta
Pos = Annotated[float, Meta(gt=0.0, le=1e6)]
FiniteF = Annotated[float, Meta(ge=-1e6, le=1e6)]
NonNeg = Annotated[float, Meta(ge=0.0, le=1e6)]
Prob = Annotated[float, Meta(ge=0.0, le=1.0)]
Port = Annotated[int, Meta(ge=1, le=65535)]
Endpoint = Annotated[str, Meta(pattern=r"^(tcp|udp|tls|quic|ws)/[^\s]+:[0-9]{1,5}$")]
RobotId = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,32}$")]
Prefix = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")]
NodeName = Literal["controller", "bridge", "sim", "mirror", "mocap"]
NODES: tuple[str, ...] = ("controller", "bridge", "sim", "mirror", "mocap")
HostPort = Annotated[str, Meta(pattern=r"^[^\s:]+:[0-9]{1,5}$")]
Namespace = Annotated[str, Meta(pattern=r"^(/?[A-Za-z][A-Za-z0-9_]*)*$")]


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the file and the field."""


class _Base(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    pass


def _port_of(address: str) -> int:
    """The port number at the end of an endpoint or ``host:port`` string (the patterns ensure digits)."""
    return int(address.rsplit(":", 1)[1])


def _check_ports(addresses, field: str) -> None:
    """Refuse a port outside 1..65535 (the patterns let five digits through), naming the field.

    msgspec adds the table's path (``- at `$.zenoh```) to the message."""
    for a in addresses:
        if a is not None and not 1 <= _port_of(a) <= 65535:
            raise ValueError(f"{field}: port {_port_of(a)} of {a!r} is not in 1..65535")


class ZenohConfig(_Base):
    """How the processes find each other.

    In ``peer`` mode each node listens on its own endpoint from ``endpoints``
    and connects to every other node's, with multicast scouting off: a full
    mesh on explicit addresses, no router.  ``connect`` adds endpoints
    (a router, a motion-capture bridge).  In ``client`` mode a node listens
    on nothing and connects to ``connect`` (the router; see docs/security.md).
    ``config_file`` names a Zenoh JSON5 file (TLS, authentication, access
    control) whose settings are applied first and then completed with these;
    ``{node}`` in it is replaced by the node's name, so that each node loads
    its own credentials.
    """

    mode: Literal["peer", "client"] = "peer"
    endpoints: dict[NodeName, Endpoint] = msgspec.field(
        default_factory=lambda: {n: f"tcp/127.0.0.1:{7447 + i}" for i, n in enumerate(NODES[:4])}
    )
    connect: list[Endpoint] = []
    config_file: str | None = None

    def __post_init__(self):
        _check_ports(self.endpoints.values(), "endpoints")
        _check_ports(self.connect, "connect")


class LinkConfig(_Base):
    """The robot's link, as the bridge sees it; ``kind`` picks the adapter.

    ``udp`` (our authenticated frames to ``robot-bridge agent`` on the robot,
    or to the sim robot): ``host``/``port`` of the robot end, ``key_file`` a
    file holding the robot's HMAC-SHA256 key (hex or raw, at least 16 bytes);
    left unset in a sim run, the launcher makes a fresh key for the run.

    ``kobuki`` (the base's own serial protocol, from the host): ``device`` a
    serial port (115200 8N1) or ``tcp`` a ``host:port`` serial-over-TCP bridge.

    ``ros2`` (geometry_msgs/Twist in CDR on Zenoh, as zenoh-bridge-ros2dds
    exposes a ROS 2 topic): ``topic`` under ``namespace``; ``key_style``
    ``bridge`` (zenoh-bridge-ros2dds keys) or ``rmw_zenoh`` (keys
    ``<domain_id>/<topic>/<type>/<hash>``; ``type_hash`` ``rihs01`` for Jazzy
    and later, ``unsupported`` for Humble's ``TypeHashNotSupported``);
    ``odom_topic`` the nav_msgs/Odometry topic read back for LinkStats.
    """

    kind: Literal["udp", "kobuki", "ros2"] = "udp"
    host: str = "127.0.0.1"
    port: Port = 9100
    key_file: str | None = None
    device: str | None = None
    tcp: HostPort | None = None
    baud: Annotated[int, Meta(ge=1200, le=4_000_000)] = 115200
    namespace: Namespace = ""
    topic: Annotated[str, Meta(pattern=r"^[A-Za-z][A-Za-z0-9_/]*$")] = "cmd_vel"
    key_style: Literal["bridge", "rmw_zenoh"] = "bridge"
    domain_id: Annotated[int, Meta(ge=0, le=232)] = 0
    type_hash: Literal["rihs01", "unsupported"] = "rihs01"
    odom_topic: Annotated[str, Meta(pattern=r"^[A-Za-z][A-Za-z0-9_/]*$")] = "odom"

    def __post_init__(self):
        _check_ports([self.tcp], "tcp")
        if self.kind == "kobuki" and (self.device is None) == (self.tcp is None):
            raise ValueError("a kobuki link needs exactly one of device (serial port) or tcp (host:port)")


class RobotConfig(_Base):
    """One robot: its id (the key chunk), link, limits and geometry.

    ``x0``: where the sim robot starts (m, m, rad); ignored on hardware.
    """

    id: RobotId
    x0: tuple[FiniteF, FiniteF, FiniteF] | None = None
    mocap_body: Annotated[str, Meta(min_length=1, max_length=64)] | None = None
    link: LinkConfig = msgspec.field(default_factory=LinkConfig)
    limits: Limits = msgspec.field(default_factory=Limits)
    drive: DiffDrive = msgspec.field(default_factory=DiffDrive)


class ControllerConfig(_Base):
    """The controller node.

    ``law``: bc, adp_uub, adp_fxt (the paper's law) or adp_fxt_nh (the named
    variant, docs/variant.md).  ``scenario``: the paper scenario whose
    gains, reference and start pose are the defaults.  ``trajectory``: the
    reference to track (a scenario name, ``figure-eight``, or ``csv`` with
    ``trajectory_file``).  ``adp``/``bc``: gain overrides, checked whole.
    ``nh``: gains of the variant adp_fxt_nh (used only by it).
    ``pose_timeout``: a pose older than this stops the robot and freezes the
    weights (s).  ``max_pose_age``: older poses are rejected outright (s).
    ``rate_hz``: the nominal pose rate the gains are checked against.
    ``checkpoint_interval``: seconds between weight checkpoints;
    ``resume``: start from a valid checkpoint in ``checkpoint_dir`` rather
    than the configured initial weights (default folder: the run folder, so
    a restarted controller resumes within a run; name a fixed folder to carry
    learning from run to run).  ``rate_check``: at start-up, simulate the law
    at ``rate_hz`` and at 4x that, and warn when they disagree by more than 5 %.
    """

    law: Literal["bc", "adp_uub", "adp_fxt", "adp_fxt_nh"] = "adp_fxt"
    scenario: Literal["paper-sim", "paper-exp"] = "paper-exp"
    trajectory: Literal["paper-sim", "paper-exp", "figure-eight", "csv"] = "paper-exp"
    trajectory_file: str | None = None
    duration: Pos | None = None
    adp: dict = {}
    bc: dict = {}
    nh: NHGains = msgspec.field(default_factory=NHGains)
    pose_timeout: Pos = 0.2
    max_pose_age: Pos = 1.0
    rate_hz: Pos = 120.0
    state_rate_hz: Pos = 50.0
    checkpoint_interval: Pos = 5.0
    checkpoint_dir: str | None = None
    resume: bool = True
    rate_check: bool = True


class BridgeConfig(_Base):
    """The bridge node: ``cmd_timeout`` (s) without a command sends stop frames;
    ``send_rate_hz`` caps frames per second per robot; ``reply_timeout`` (s)
    after which an unanswered frame counts as lost; ``stats_rate_hz`` for LinkStats."""

    cmd_timeout: Pos = 0.5
    send_rate_hz: Pos = 250.0
    reply_timeout: Pos = 0.25
    stats_rate_hz: Pos = 2.0
    keepalive_hz: Pos = 20.0


class SimConfig(_Base):
    """The simulated robot and motion-capture feed.

    ``physics_rate_hz``: plant integration rate.  ``mocap_rate_hz``, ``noise``
    (x m, y m, theta rad standard deviations), ``latency`` (s) and ``dropout``
    (probability a frame is not published) shape the pose feed.  ``slip``:
    fraction of wheel speed lost; ``disturbance``: a constant extra (v m/s,
    w rad/s).  ``cmd_timeout``: the robot stops itself after this long
    without a valid frame (s).  ``seed`` for the noise.
    """

    enabled: bool = True
    physics_rate_hz: Pos = 500.0
    mocap_rate_hz: Pos = 120.0
    noise: tuple[NonNeg, NonNeg, NonNeg] = (0.0, 0.0, 0.0)
    latency: NonNeg = 0.0
    dropout: Prob = 0.0
    slip: Annotated[float, Meta(ge=0.0, lt=1.0)] = 0.0
    disturbance: tuple[FiniteF, FiniteF] = (0.0, 0.0)
    cmd_timeout: Pos = 0.5
    seed: Annotated[int, Meta(ge=0, le=2**32 - 1)] = 0


class MocapConfig(_Base):
    """Where poses come from when there is no sim robot.

    ``none``: something else publishes Pose messages on the pose keys.
    ``natnet``: an OptiTrack Motive server at ``server`` (command port
    ``command_port``, data on ``data_port``, multicast group ``multicast`` or
    unicast when empty), ``local`` the host's interface address.
    ``ros2``: geometry_msgs/PoseStamped in CDR on the Zenoh key ``topic``
    (``{body}`` is replaced by the robot's ``mocap_body``, default its id).
    Bodies are matched to robots by ``mocap_body`` (a NatNet rigid-body name
    or numeric id).  ``up_axis``: which world axis of the source points up:
    ``y`` (Motive's default), ``z`` (Motive set to Z-up; ROS REP 103), or
    ``auto`` (y for natnet, z for ros2); a wrong choice gives wrong headings
    or "tilt" rejects (docs/mocap.md).  The ``topic`` default follows
    vrpn_client_ros; vrpn_mocap publishes ``vrpn_mocap/{body}/pose``.
    """

    kind: Literal["none", "natnet", "ros2"] = "none"
    up_axis: Literal["auto", "y", "z"] = "auto"
    server: str = "127.0.0.1"
    local: str = "0.0.0.0"
    multicast: str = "239.255.42.99"
    command_port: Port = 1510
    data_port: Port = 1511
    topic: Annotated[str, Meta(pattern=r"^[A-Za-z0-9_/{}]+$")] = "vrpn_client_node/{body}/pose"


class AgentConfig(_Base):
    """``robot-bridge agent``, on the robot's onboard computer.

    ``robot``: the robot id it serves (one of ``[[robots]]``); it listens on
    ``listen`` with the port of that robot's link, checks every frame with
    the robot's key, and drives ``base``: ``kobuki`` over ``device`` or
    ``tcp`` (serial-over-TCP), or ``sim`` (a simulated base, as sim-robot
    runs).  ``cmd_timeout``: stop the base after this long without a valid frame.
    """

    robot: RobotId | None = None
    listen: str = "0.0.0.0"
    base: Literal["kobuki", "sim"] = "kobuki"
    device: str | None = None
    tcp: HostPort | None = None
    baud: Annotated[int, Meta(ge=1200, le=4_000_000)] = 115200
    cmd_timeout: Pos = 0.5

    def __post_init__(self):
        _check_ports([self.tcp], "tcp")


class MirrorConfig(_Base):
    """The Rerun mirror: ``record`` writes ``path`` (relative to the run directory),
    ``live`` serves a gRPC stream and a web viewer on the given ports and records too,
    ``off`` runs no mirror."""

    mode: Literal["record", "live", "off"] = "record"
    path: str = "recording.rrd"
    bind: str = "127.0.0.1"
    grpc_port: Port = 9876
    web_port: Port = 9090


class Config(_Base):
    """The whole lab.  ``prefix``: first chunks of every key.  ``run_dir``: where
    recordings, checkpoints, event logs and summaries go (a fresh sub-folder per run)."""

    prefix: Prefix = "adp"
    run_dir: str = "runs"
    zenoh: ZenohConfig = msgspec.field(default_factory=ZenohConfig)
    controller: ControllerConfig = msgspec.field(default_factory=ControllerConfig)
    bridge: BridgeConfig = msgspec.field(default_factory=BridgeConfig)
    sim: SimConfig = msgspec.field(default_factory=SimConfig)
    mirror: MirrorConfig = msgspec.field(default_factory=MirrorConfig)
    mocap: MocapConfig = msgspec.field(default_factory=MocapConfig)
    agent: AgentConfig = msgspec.field(default_factory=AgentConfig)
    robots: Annotated[list[RobotConfig], Meta(min_length=1, max_length=64)] = msgspec.field(
        default_factory=lambda: [RobotConfig(id="qbot1")]
    )

    def __post_init__(self):
        ids = [r.id for r in self.robots]
        if len(set(ids)) != len(ids):
            raise ValueError(f"robot ids must be unique, got {ids}")
        ports = [(r.link.host, r.link.port) for r in self.robots if r.link.kind == "udp"]
        if len(set(ports)) != len(ports):
            raise ValueError("two robots share one link address")
        if self.controller.trajectory == "csv" and not self.controller.trajectory_file:
            raise ValueError("trajectory = 'csv' needs trajectory_file - at `$.controller`")
        if self.sim.enabled and self.mocap.kind != "none":
            raise ValueError("the sim robot publishes the poses: set sim.enabled = false to use mocap - at `$.mocap`")
        if self.agent.robot is not None and self.agent.robot not in ids:
            raise ValueError(f"agent.robot {self.agent.robot!r} is not one of the robots {ids} - at `$.agent`")

    # Derived, validated pieces -------------------------------------------------

    def gains(self) -> tuple[ADPGains, BCGains]:
        """The controller's gains: the scenario's, with the config's overrides applied."""
        sc = SCENARIOS[self.controller.scenario]
        try:
            return (
                merge_gains(sc.adp, self.controller.adp, ADPGains, "controller.adp"),
                merge_gains(sc.bc, self.controller.bc, BCGains, "controller.bc"),
            )
        except ParamsError as e:
            raise ConfigError(str(e)) from None

    def x0(self, robot: RobotConfig) -> tuple[float, float, float]:
        """The sim robot's start pose: its own ``x0`` or the scenario's."""
        return robot.x0 if robot.x0 is not None else SCENARIOS[self.controller.scenario].x0

    def duration(self) -> float:
        """Trajectory length, s: the configured one or the scenario's (60 s)."""
        if self.controller.duration is not None:
            return self.controller.duration
        return SCENARIOS[self.controller.scenario].duration


def decode_config(text: bytes | str, source: str = "<config>") -> Config:
    """Decode and validate a config; ConfigError names ``source`` and the field."""
    try:
        cfg = msgspec.toml.decode(text, type=Config)
    except msgspec.ValidationError as e:
        raise ConfigError(f"{source}: {e}") from None
    except msgspec.DecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    try:
        cfg.gains()
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
    return cfg


def default_config_path() -> Path:
    """The embedded default config (the same file as ``deploy/sim.toml``)."""
    return Path(__file__).with_name("sim_default.toml")


def load_config(path: str | Path | None) -> Config:
    """Load ``path``, or the embedded sim default when ``path`` is None."""
    p = Path(path) if path is not None else default_config_path()
    try:
        text = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except OSError as e:
        raise ConfigError(f"cannot read config {p}: {e.strerror}") from None
    return decode_config(text, str(p))



def _type_name(t) -> str:
    import typing

    origin = typing.get_origin(t)
    if origin is typing.Annotated:
        base, *meta = typing.get_args(t)
        name = _type_name(base)
        bounds = []
        for m in meta:
            if isinstance(m, msgspec.Meta):
                for attr, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="), ("min_length", "len >="),
                                  ("max_length", "len <=")):
                    v = getattr(m, attr)
                    if v is not None:
                        bounds.append(f"{sym} {v:g}" if isinstance(v, float) else f"{sym} {v}")
                if m.pattern:
                    bounds.append("pattern")
        return f"{name} ({', '.join(bounds)})" if bounds else name
    if origin is Literal:
        return " \\| ".join(repr(a).replace("'", '"') for a in typing.get_args(t))
    if origin in (typing.Union,) or str(origin) == "<class 'types.UnionType'>":
        return " or ".join(_type_name(a) for a in typing.get_args(t))
    if origin is tuple:
        return "[" + ", ".join(_type_name(a) for a in typing.get_args(t)) + "]"
    if origin in (list, dict):
        return f"{origin.__name__}[{', '.join(_type_name(a) for a in typing.get_args(t))}]"
    if t is type(None):
        return "none"
    return getattr(t, "__name__", str(t))


def config_reference() -> str:
    """Markdown reference of every config table and field, generated from the Structs themselves."""
    import inspect

    tables = [
        ("(top level)", Config), ("[zenoh]", ZenohConfig), ("[controller]", ControllerConfig),
        ("[controller.adp]", ADPGains), ("[controller.bc]", BCGains), ("[controller.nh]", NHGains),
        ("[bridge]", BridgeConfig),
        ("[sim]", SimConfig), ("[mirror]", MirrorConfig), ("[mocap]", MocapConfig), ("[agent]", AgentConfig),
        ("[[robots]]", RobotConfig), ("[robots.link]", LinkConfig), ("[robots.limits]", Limits),
        ("[robots.drive]", DiffDrive),
    ]
    out = ["# Configuration reference", "",
           "Generated from `adp_service/config.py` by `python -m adp_service.config`; the tests check it is current.",
           "Every field is optional unless marked required; unknown fields are refused. `[controller.adp]` and",
           "`[controller.bc]` override the gains of `controller.scenario` field by field; `[controller.nh]` sets",
           "the variant's (the same for both scenarios).", ""]
    for title, cls in tables:
        out += [f"## {title}", "", inspect.cleandoc(cls.__doc__ or ""), "", "| field | type | default |", "|---|---|---|"]
        info = msgspec.inspect.type_info(cls)
        hints = __import__("typing").get_type_hints(cls, include_extras=True)
        for f in info.fields:
            if f.name in ("adp", "bc") and cls is ControllerConfig:
                default = "the scenario's gains"
            elif f.required:
                default = "**required**"
            elif f.default is not msgspec.NODEFAULT:
                default = f"`{json_default(f.default)}`"
            else:
                default = f"`{json_default(f.default_factory())}`"
            if isinstance(hints.get(f.name), type) and issubclass(hints[f.name], msgspec.Struct):
                default = "see its table"
            out.append(f"| `{f.name}` | {_type_name(hints[f.name])} | {default} |")
        out.append("")
    return "\n".join(out)


def json_default(v) -> str:
    import json

    if isinstance(v, msgspec.Struct):
        return "{...}"
    if isinstance(v, list) and v and isinstance(v[0], msgspec.Struct):
        return "[...]"
    return json.dumps(msgspec.to_builtins(v))


if __name__ == "__main__":
    print(config_reference())
