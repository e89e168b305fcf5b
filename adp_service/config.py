"""Typed configuration of the networked lab, decoded from TOML by msgspec.

One file configures every process: the controller, the bridge, the sim
robot and the Rerun mirror each read their own table and the shared ones.
Unknown fields, wrong types and out-of-range values are refused at load with
the path to the field (``Expected `float` >= 0.01 - at `$.bridge.cmd_timeout```).

``deploy/sim.toml`` is the embedded default (:data:`DEFAULT_CONFIG_TOML`);
``deploy/lab.toml`` is the starting point for real equipment.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, ClassVar, Literal, Union

import msgspec

from .core.gains import ADPGains, BCGains, NHGains
from .core.plant import DiffDrive, Limits
from .core.scenarios import SCENARIOS, ParamsError, merge_gains

__all__ = [
    "ConfigError",
    "ZenohConfig",
    "RouterSpec",
    "LinkConfig",
    "UdpLinkConfig",
    "KobukiLinkConfig",
    "Ros2LinkConfig",
    "RobotConfig",
    "FleetConfig",
    "MAX_ROBOTS",
    "ControllerConfig",
    "ControllerRole",
    "BridgeConfig",
    "SimConfig",
    "MirrorConfig",
    "MocapConfig",
    "AgentConfig",
    "NodeRealtime",
    "RealtimeConfig",
    "Config",
    "NODES",
    "load_config",
    "read_file",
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
    """The port at the end of an endpoint or ``host:port`` string (the patterns ensure digits)."""
    return int(address.rsplit(":", 1)[1])


def _check_ports(addresses, field: str) -> None:
    """Refuse a port outside 1..65535 (the patterns let five digits through), naming the field.

    msgspec adds the table's path (``- at `$.zenoh```) to the message."""
    for a in addresses:
        if a is not None and not 1 <= _port_of(a) <= 65535:
            raise ValueError(f"{field}: port {_port_of(a)} of {a!r} is not in 1..65535")


def _m(unit: str, description: str, **bounds) -> msgspec.Meta:
    """A field's Meta: bounds, ``description`` and ``unit`` (shown by :func:`config_reference`)."""
    return Meta(description=description, extra={"unit": unit}, **bounds)


# Bounds a lab robot has: a rate from a slow dashboard to a fast motion-capture system, a
# timeout from one loop period to a few seconds, a coordinate within a large hall.  Absurd but
# legal floats (1e-300 Hz, 1e6 Hz, 1e-9 s, 1e300 m) are refused at load with the field named.
MAX_COORD = 1000.0  # m: |x|, |y| of a start pose or a trajectory point
MAX_HEADING = 1000.0  # rad: |theta| (unwrapped headings of a long path)
MAX_SPEED = 10.0  # m/s: |v| of a reference or a disturbance
MAX_TURN = 100.0  # rad/s: |w| of a reference or a disturbance
MAX_DURATION = 86400.0  # s: one day


class RouterSpec(_Base):
    """One router the launcher starts (`[zenoh.routers.<name>]`), as `adp-service router FILE
    --listen ... --connect ... --node NAME`; its user and password for the routers it connects to
    come from `zenoh.config_file` with `{node}` = its name."""

    file: Annotated[str, _m("", "the router's Zenoh JSON5 file (TLS, users, access list)")]
    listen: Annotated[
        list[Endpoint], _m("", "its listen endpoints, in place of the file's (TLS only)")
    ] = []
    connect: Annotated[list[Endpoint], _m("", "the other routers it connects to")] = []

    def __post_init__(self):
        _check_ports([*self.listen, *self.connect], "routers")


class ZenohConfig(_Base):
    """How the processes find each other.

    In ``peer`` mode each node listens on its own endpoint from ``endpoints``
    and connects to every other node's, with multicast scouting off: a full
    mesh on explicit addresses, no router; an endpoint beyond loopback is
    refused unless ``open_peer`` is true.  In ``client`` mode a node
    listens on nothing and connects to ``connect`` (the TLS router; see
    docs/security.md).  ``{node}`` in ``config_file`` is replaced by the
    node's name, so that each node loads its own credentials.
    """

    mode: Annotated[
        Literal["peer", "client"],
        _m(
            "",
            "peer: a full mesh on `endpoints`; client: every node a client of the router in "
            "`connect`",
        ),
    ] = "peer"
    endpoints: Annotated[
        dict[NodeName, Endpoint], _m("", "each node's listening endpoint (peer mode)")
    ] = msgspec.field(
        default_factory=lambda: {n: f"tcp/127.0.0.1:{7447 + i}" for i, n in enumerate(NODES[:4])}
    )
    connect: Annotated[
        list[Endpoint],
        _m(
            "",
            "endpoints every node also connects to: the router (client mode), a motion-capture "
            "bridge",
        ),
    ] = []
    connect_of: Annotated[
        dict[Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,32}$")], list[Endpoint]],
        _m(
            "",
            "a node's own endpoints to connect to, by node name, in place of `connect`: on a lab "
            "of several hosts, each node is a client of its own host's router",
        ),
    ] = {}
    routers: Annotated[
        dict[Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,32}$")], RouterSpec],
        _m(
            "",
            "routers by name, which the launcher starts before the nodes (`adp-service "
            "router`): the simulated lab of several hosts on one machine; see "
            "[zenoh.routers.<name>]",
        ),
    ] = {}
    config_file: Annotated[
        str | None,
        _m(
            "", "Zenoh JSON5 file applied first (TLS, user and password); `{node}`: the node's name"
        ),
    ] = None
    open_peer: Annotated[
        bool,
        _m(
            "",
            "allow a peer endpoint on a non-loopback address: anyone on that network can then "
            "join the mesh and put poses and commands (docs/security.md); every node warns at "
            "start",
        ),
    ] = False
    shared_memory: Annotated[
        bool,
        _m(
            "",
            "Zenoh's shared-memory transport for messages over 3 KiB between nodes of one host "
            "(a fleet's frames). Off: Zenoh sets its pool up at a node's first such message, "
            "an 8-11 ms stall of that node's control path, and each pool adds 16 MiB to the "
            "memory of every node that maps it (docs/fleet.md)",
        ),
    ] = False

    def __post_init__(self):
        _check_ports(self.endpoints.values(), "endpoints")
        _check_ports(self.connect, "connect")
        for eps in self.connect_of.values():
            _check_ports(eps, "connect_of")
        if self.mode == "peer" and not self.open_peer and self.open_endpoints():
            n, ep = next(iter(self.open_endpoints().items()))
            raise ValueError(
                f"endpoints: {n} listens on {ep}, open to the network: use the secure router "
                '(mode = "client", docs/security.md) or set open_peer = true to accept it'
            )

    def open_endpoints(self) -> dict[str, str]:
        """The peer endpoints that listen beyond loopback (none in client mode)."""
        if self.mode != "peer":
            return {}
        return {n: ep for n, ep in self.endpoints.items() if not _is_loopback_endpoint(ep)}


def _is_loopback_endpoint(ep: str) -> bool:
    """Whether a Zenoh endpoint listens on loopback only: localhost or a loopback address.

    Any other host name counts as open (it is not resolved: a config loads without DNS).
    """
    import ipaddress

    host = ep.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


_KEY_FILE = _m(
    "",
    "file holding the robot's HMAC-SHA256 key (hex or raw, >= 16 bytes); unset in a "
    "sim run: "
    "a fresh key per run in {run_dir}/keys/{id}.key",
)
_TOPIC = Annotated[str, Meta(pattern=r"^[A-Za-z][A-Za-z0-9_/]*$")]


class _Link(_Base, tag_field="kind"):
    pass


class UdpLinkConfig(_Link, tag="udp"):
    """``kind = "udp"``: our authenticated frames to ``robot-bridge agent`` on the robot, or to
    the sim robot."""

    kind: ClassVar[str] = "udp"
    host: Annotated[
        str, _m("", "address of the robot end (robot-bridge agent, or the sim robot)")
    ] = "127.0.0.1"
    port: Annotated[Port, _m("", "UDP port of the robot end")] = 9100
    key_file: Annotated[str | None, _KEY_FILE] = None


class KobukiLinkConfig(_Link, tag="kobuki"):
    """``kind = "kobuki"``: the base's own serial protocol, from the host; exactly one of
    ``device`` and ``tcp``."""

    kind: ClassVar[str] = "kobuki"
    device: Annotated[str | None, _m("", "serial port of the base (115200 8N1)")] = None
    tcp: Annotated[HostPort | None, _m("", "host:port of a serial-over-TCP bridge")] = None
    baud: Annotated[int, _m("baud", "serial line rate", ge=1200, le=4_000_000)] = 115200

    def __post_init__(self):
        _check_ports([self.tcp], "tcp")
        if (self.device is None) == (self.tcp is None):
            raise ValueError(
                "a kobuki link needs exactly one of device (serial port) or tcp (host:port)"
            )


class Ros2LinkConfig(_Link, tag="ros2"):
    """``kind = "ros2"``: geometry_msgs/Twist in CDR on Zenoh, as zenoh-bridge-ros2dds or
    rmw_zenoh expose a ROS 2 topic; nav_msgs/Odometry read back for LinkStats."""

    kind: ClassVar[str] = "ros2"
    namespace: Annotated[Namespace, _m("", "ROS 2 namespace of the robot's topics")] = ""
    topic: Annotated[_TOPIC, _m("", "the Twist command topic")] = "cmd_vel"
    key_style: Annotated[
        Literal["bridge", "rmw_zenoh"],
        _m("", "bridge: zenoh-bridge-ros2dds keys; rmw_zenoh: <domain_id>/<topic>/<type>/<hash>"),
    ] = "bridge"
    domain_id: Annotated[int, _m("", "ROS_DOMAIN_ID (rmw_zenoh keys)", ge=0, le=232)] = 0
    type_hash: Annotated[
        Literal["rihs01", "unsupported"],
        _m("", "rihs01: Jazzy and later; unsupported: Humble's TypeHashNotSupported (rmw_zenoh)"),
    ] = "rihs01"
    odom_topic: Annotated[_TOPIC, _m("", "the nav_msgs/Odometry topic read back")] = "odom"


LinkConfig = UdpLinkConfig | KobukiLinkConfig | Ros2LinkConfig
"""The robot's link, as the bridge sees it: ``kind`` (udp, the default; kobuki; ros2) picks
the struct, and each kind has only its own fields."""

_XY = Annotated[float, _m("m", "position", ge=-MAX_COORD, le=MAX_COORD)]
_HEADING = Annotated[float, _m("rad", "heading", ge=-MAX_HEADING, le=MAX_HEADING)]


class RobotConfig(_Base):
    """One robot: its id (the key chunk), link, limits and geometry."""

    id: Annotated[RobotId, _m("", "the robot's id, a chunk of its keys")]
    x0: Annotated[
        tuple[_XY, _XY, _HEADING] | None,
        _m("m, m, rad", "where the sim robot starts; ignored on hardware; default: the scenario's"),
    ] = None
    mocap_body: Annotated[
        Annotated[str, Meta(min_length=1, max_length=64)] | None,
        _m("", "its motion-capture body (NatNet rigid-body name or id); default: the id"),
    ] = None
    link: Annotated[LinkConfig, _m("", "the robot's link: see [robots.link]")] = msgspec.field(
        default_factory=UdpLinkConfig
    )
    limits: Limits = msgspec.field(default_factory=Limits)
    drive: DiffDrive = msgspec.field(default_factory=DiffDrive)
    offset: Annotated[
        tuple[_XY, _XY],
        _m(
            "m, m",
            "where the robot works: its reference is the trajectory moved by this, and so is the "
            "sim robot's start pose",
        ),
    ] = (0.0, 0.0)


MAX_ROBOTS = 1000
"""Robots one config may hold, the explicit ones and the fleet's together."""

_Switch = Literal["auto", "on", "off"]


class FleetConfig(_Base):
    """Many robots from one table: ``count`` robots appended to the explicit ``[[robots]]``.

    Robot ``i`` (1 .. ``count``) is named ``id_pattern.format(i=i)``, placed at its offset on
    a grid (rows of ceil(sqrt(count)), ``spacing`` apart, robot 1 at (0, 0)) or a ring
    (neighbours ``spacing`` apart around the origin), and gets the ``link`` template: a udp link
    at ``port + i - 1`` (``{id}`` in ``key_file`` is its id), a ros2 link in namespace
    ``{namespace}/{id}``.  With a ``[fleet]`` of ``count`` >= 1 and no ``[[robots]]``, the fleet
    is every robot.  ``frames`` and ``per_robot_keys`` choose the pose and command keys for any
    number of robots (``auto``: frames for more than one robot, per-robot keys for one).
    """

    count: Annotated[int, _m("", "robots generated (0: none)", ge=0, le=MAX_ROBOTS)] = 0
    id_pattern: Annotated[
        str,
        _m("", "the robots' ids, Python format with i = 1 .. count", min_length=1, max_length=64),
    ] = "bot{i:03d}"
    layout: Annotated[
        Literal["grid", "ring"], _m("", "grid: rows of ceil(sqrt(count)); ring: a circle")
    ] = "grid"
    spacing: Annotated[float, _m("m", "distance between neighbouring robots", gt=0.0, le=100.0)] = (
        3.0
    )
    link: Annotated[
        LinkConfig, _m("", "the link template: udp (port + i - 1) or ros2 (namespace/id)")
    ] = msgspec.field(default_factory=UdpLinkConfig)
    limits: Limits = msgspec.field(default_factory=Limits)
    drive: DiffDrive = msgspec.field(default_factory=DiffDrive)
    frames: Annotated[
        _Switch,
        _m(
            "",
            "PoseFrame / CommandFrame on {prefix}/mocap/frame and {prefix}/bridges/{name}/cmd; "
            "auto: when the lab has more than one robot or per_robot_keys is off, and the "
            "controller runs one trajectory (missions, mode = service, use the per-robot keys)",
        ),
    ] = "auto"
    per_robot_keys: Annotated[
        _Switch,
        _m(
            "",
            "per-robot pose and wheels/cmd keys (single-robot tools, ROS 2 interop); auto: when "
            "the lab has one robot or frames are off",
        ),
    ] = "auto"

    def __post_init__(self):
        if self.frames == "off" and self.per_robot_keys == "off":
            raise ValueError(
                "frames = off and per_robot_keys = off leave no key for poses and commands"
            )
        if self.count == 0:
            return
        ids = [self.robot_id(1), self.robot_id(self.count)]
        if self.count > 1 and ids[0] == ids[1]:
            raise ValueError(
                f"id_pattern {self.id_pattern!r} gives every robot the id {ids[0]!r}: "
                "put {i} in it"
            )
        if isinstance(self.link, KobukiLinkConfig):
            raise ValueError(
                "a kobuki link is one serial port per robot: give each its own [[robots]] table"
            )
        if isinstance(self.link, UdpLinkConfig) and self.link.port + self.count - 1 > 65535:
            raise ValueError(
                f"link.port {self.link.port} + {self.count} robots goes beyond port 65535"
            )
        reach = max(abs(c) for xy in self.offsets() for c in xy)
        if reach > MAX_COORD:
            raise ValueError(
                f"{self.count} robots {self.spacing:g} m apart on a {self.layout} reach "
                f"{reach:.0f} m, beyond {MAX_COORD:g} m: lower spacing"
            )

    def robot_id(self, i: int) -> str:
        """Robot ``i``'s id (1-based); ValueError naming the pattern when it is not a valid id."""
        try:
            rid = self.id_pattern.format(i=i)
        except (KeyError, IndexError, ValueError) as e:
            raise ValueError(
                f"id_pattern {self.id_pattern!r} is not a format of i alone (e.g. 'bot{{i:03d}}'): "
                f"{e}"
            ) from None
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,32}", rid):
            raise ValueError(
                f"id_pattern {self.id_pattern!r} gives {rid!r} for robot {i}: an id is 1 to 32 of "
                "A-Z a-z 0-9 _ -"
            )
        return rid

    def offsets(self) -> list[tuple[float, float]]:
        """Each generated robot's offset (m), robot 1 first."""
        n, s = self.count, self.spacing
        if self.layout == "ring" and n > 1:
            radius = s / (2.0 * math.sin(math.pi / n))
            return [
                (radius * math.cos(2 * math.pi * k / n), radius * math.sin(2 * math.pi * k / n))
                for k in range(n)
            ]
        cols = math.isqrt(n - 1) + 1  # ceil(sqrt(n))
        return [((k % cols) * s, (k // cols) * s) for k in range(n)]

    def robots(self) -> list[dict]:
        """The generated ``[[robots]]`` tables (plain dicts, validated as RobotConfig by the
        caller)."""
        link = msgspec.to_builtins(self.link)
        link["kind"] = self.link.kind
        limits, drive = msgspec.to_builtins(self.limits), msgspec.to_builtins(self.drive)
        out = []
        for i, off in enumerate(self.offsets(), start=1):
            rid = self.robot_id(i)
            lk = dict(link)
            if lk["kind"] == "udp":
                lk["port"] = self.link.port + i - 1  # type: ignore[union-attr]
                if lk.get("key_file"):
                    lk["key_file"] = lk["key_file"].replace("{id}", rid)
            elif lk["kind"] == "ros2":
                lk["namespace"] = f"{lk.get('namespace', '')}/{rid}"
            out.append(
                {"id": rid, "offset": list(off), "link": lk, "limits": limits, "drive": drive}
            )
        return out


def _timeout(description: str, lo: float = 0.01, hi: float = 10.0):
    return _m("s", description, ge=lo, le=hi)


def _rate(description: str, lo: float, hi: float):
    return _m("Hz", description, ge=lo, le=hi)


ControllerName = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,32}$")]
RobotPick = Annotated[str, Meta(pattern=r"^(\*|[A-Za-z0-9_-]{1,32})$")]
"""A robot id, or ``*``: every robot of the config."""
Owns = Annotated[list[RobotPick], _m("", "robots it drives from the start (`*`: every robot)")]
StandbyFor = Annotated[
    list[RobotPick],
    _m("", "robots it takes over when their owner dies or falls silent (`*`: every robot)"),
]
Priority = Annotated[
    int, _m("", "among live standbys of a robot, the highest takes it over", ge=0, le=1000)
]


class ControllerRole(_Base):
    """One controller process of a lab with more than one (`[[controller.roles]]`).

    The launcher starts one controller per role, each as its own node named ``name``
    (`--node NAME`); the role's ``owns``, ``standby_for`` and ``priority`` replace those of
    `[controller]`, every other setting is shared (docs/reliability.md, failover).
    """

    name: Annotated[ControllerName, _m("", "the controller's name: node, owner and stats file")]
    owns: Owns = []
    standby_for: StandbyFor = []
    priority: Priority = 0
    elsewhere: Annotated[
        bool,
        _m(
            "",
            "it runs on another host: the launcher here does not start it (there: `python -m "
            "adp_service.controller --config FILE --node NAME --run-dir DIR`)",
        ),
    ] = False


class ControllerConfig(_Base):
    """The controller node: the law, the reference, and how it treats poses.

    ``adp``/``bc`` override the scenario's gains, checked whole; ``nh`` sets
    the gains of the variant adp_fxt_nh (docs/variant.md).
    """

    law: Annotated[
        Literal["bc", "adp_uub", "adp_fxt", "adp_fxt_nh"],
        _m("", "bc, adp_uub, adp_fxt (the paper's law) or adp_fxt_nh (the named variant)"),
    ] = "adp_fxt"
    scenario: Annotated[
        Literal["paper-sim", "paper-exp"],
        _m("", "the paper scenario whose gains, reference and start pose are the defaults"),
    ] = "paper-exp"
    trajectory: Annotated[
        Literal["paper-sim", "paper-exp", "figure-eight", "csv"],
        _m("", "the reference to track: a scenario's, figure-eight, or csv (trajectory_file)"),
    ] = "paper-exp"
    trajectory_file: Annotated[
        str | None, _m("", "CSV with header t,x,y[,theta,v,w] (s, m, m, rad, m/s, rad/s), UTF-8")
    ] = None
    duration: Annotated[
        Annotated[float, Meta(ge=0.1, le=MAX_DURATION)] | None,
        _m("s", "trajectory length; default: the scenario's (60 s)"),
    ] = None
    adp: Annotated[dict, _m("", "overrides of the scenario's ADP gains: see [controller.adp]")] = {}
    bc: Annotated[dict, _m("", "overrides of the scenario's BC gains: see [controller.bc]")] = {}
    nh: NHGains = msgspec.field(default_factory=NHGains)
    pose_timeout: Annotated[
        float, _timeout("a pose older than this stops the robot and freezes the weights")
    ] = 0.2
    max_pose_age: Annotated[float, _timeout("older poses are rejected outright")] = 1.0
    rate_hz: Annotated[
        float, _rate("the nominal pose rate the gains are checked against", 1.0, 1000.0)
    ] = 120.0
    state_rate_hz: Annotated[float, _rate("ControllerState messages per robot", 0.1, 1000.0)] = 50.0
    checkpoint_interval: Annotated[
        float, _timeout("time between weight checkpoints", 0.1, 3600.0)
    ] = 5.0
    checkpoint_dir: Annotated[
        str | None,
        _m(
            "",
            "where checkpoints go; default: the run folder (name a fixed folder to carry learning "
            "from run to "
            "run)",
        ),
    ] = None
    resume: Annotated[
        bool, _m("", "start from a valid checkpoint rather than the initial weights")
    ] = True
    rate_check: Annotated[
        bool,
        _m(
            "",
            "at start-up, simulate the law at rate_hz and 4x that; warn when they differ by more "
            "than 5 %",
        ),
    ] = True
    mode: Annotated[
        Literal["run", "service"],
        _m(
            "",
            "run: track `trajectory` once for `duration`, then exit; service: run until "
            "SIGINT/SIGTERM, each robot idle until a mission request (adp-service ctl, "
            "docs/protocol.md)",
        ),
    ] = "run"
    mission_laws: Annotated[
        list[Literal["bc", "adp_uub", "adp_fxt", "adp_fxt_nh"]],
        _m(
            "",
            "service: the laws a mission may ask for besides `law`, each with the configured "
            "gains ([controller.adp], [controller.bc], [controller.nh]) and its own weights",
        ),
    ] = []
    mission_max_error: Annotated[
        float,
        _m("m", "service: a mission fails when the error norm |z| exceeds this", gt=0.0, le=100.0),
    ] = 3.0
    mission_stale_limit: Annotated[
        float,
        _timeout(
            "service: a mission fails when the robot's poses stay stale, or its link acknowledges "
            "no frame (LinkStats), longer",
            0.1,
            60.0,
        ),
    ] = 2.0
    feedback_rate_hz: Annotated[
        float, _rate("service: MissionFeedback messages per robot", 0.1, 100.0)
    ] = 5.0
    name: Annotated[
        ControllerName,
        _m("", "this controller's name: its node, the owner its commands name, its stats file"),
    ] = "controller"
    owns: Owns = msgspec.field(default_factory=lambda: ["*"])
    standby_for: StandbyFor = []
    priority: Priority = 0
    takeover_timeout: Annotated[
        float,
        _timeout(
            "a standby takes the robot when the owner's handover stream is silent this long "
            "(or its owner token is gone)"
        ),
    ] = 0.3
    handover_rate_hz: Annotated[
        float,
        _rate(
            "Handover messages per owned robot (the state a standby continues from)", 0.5, 1000.0
        ),
    ] = 10.0
    roles: Annotated[
        list[ControllerRole],
        _m(
            "",
            "the lab's controllers when there is more than one: see [[controller.roles]]; empty: "
            "one, named `name`",
            max_length=16,
        ),
    ] = []

    def __post_init__(self):
        names = [r.name for r in self.roles]
        if len(set(names)) != len(names):
            raise ValueError(f"controller.roles: names must be unique, got {names}")
        for r in [self, *self.roles]:
            both = set(r.owns) & set(r.standby_for)
            if both:
                raise ValueError(
                    f"controller {r.name}: {sorted(both)} both in owns and standby_for"
                )

    def role(self, name: str) -> ControllerRole:
        """The role of controller ``name``: its entry in ``roles``, or this table's own fields."""
        for r in self.roles:
            if r.name == name:
                return r
        if not self.roles and name == self.name:
            return ControllerRole(
                name=name, owns=self.owns, standby_for=self.standby_for, priority=self.priority
            )
        known = ", ".join(self.names())
        raise ConfigError(f"no controller named {name!r} in the config (controllers: {known})")

    def names(self, here: bool = False) -> list[str]:
        """The lab's controllers, in start order (``here``: those the launcher here starts)."""
        return [r.name for r in self.roles if not (here and r.elsewhere)] or [self.name]


class BridgeConfig(_Base):
    """The bridge node: commands in, frames to each robot's link out."""

    name: Annotated[
        RobotId, _m("", "the bridge's name: its CommandFrames come on {prefix}/bridges/{name}/cmd")
    ] = "bridge"
    cmd_timeout: Annotated[
        float, _timeout("without a command for this long, stop frames are sent")
    ] = 0.5
    send_rate_hz: Annotated[float, _rate("cap on frames per second per robot", 1.0, 10000.0)] = (
        250.0
    )
    reply_timeout: Annotated[
        float, _timeout("an unanswered frame counts as lost after this", 0.001)
    ] = 0.25
    stats_rate_hz: Annotated[float, _rate("LinkStats messages per robot", 0.1, 100.0)] = 2.0
    keepalive_hz: Annotated[float, _rate("keepalive frames per second while idle", 0.1, 1000.0)] = (
        20.0
    )


_NOISE = Annotated[float, _m("m or rad", "standard deviation", ge=0.0, le=1.0)]


_FRAME_WINDOW = (
    "a udp frame sent further than this from the robot's clock is refused "
    "(stale_time); at most cmd_timeout, unset: cmd_timeout"
)


def _check_frame_window(table: str, window: float | None, cmd_timeout: float) -> None:
    """A frame older than the watchdog would restart the wheels it stopped: refuse the config."""
    if window is not None and window > cmd_timeout:
        raise ValueError(
            f"{table}.frame_window ({window:g} s) exceeds {table}.cmd_timeout "
            f"({cmd_timeout:g} s): a frame held back longer than the watchdog would "
            "restart the wheels it stopped"
        )


class SimConfig(_Base):
    """The simulated robot and its motion-capture feed."""

    enabled: Annotated[bool, _m("", "run the sim robot (false on real equipment)")] = True
    physics_rate_hz: Annotated[float, _rate("plant integration rate", 10.0, 2000.0)] = 500.0
    mocap_rate_hz: Annotated[float, _rate("poses per second per robot", 1.0, 1000.0)] = 120.0
    noise: Annotated[
        tuple[_NOISE, _NOISE, _NOISE],
        _m("m, m, rad", "standard deviations of the pose noise in x, y, theta"),
    ] = (0.0, 0.0, 0.0)
    latency: Annotated[float, _m("s", "capture-to-publish delay of the poses", ge=0.0, le=1.0)] = (
        0.0
    )
    dropout: Annotated[float, _m("", "probability a pose is not published", ge=0.0, le=1.0)] = 0.0
    slip: Annotated[float, _m("", "fraction of wheel speed lost", ge=0.0, lt=1.0)] = 0.0
    disturbance: Annotated[
        tuple[
            Annotated[float, Meta(ge=-MAX_SPEED, le=MAX_SPEED)],
            Annotated[float, Meta(ge=-MAX_TURN, le=MAX_TURN)],
        ],
        _m("m/s, rad/s", "a constant extra (v, w)"),
    ] = (0.0, 0.0)
    cmd_timeout: Annotated[
        float, _timeout("without a valid frame for this long the robot stops itself")
    ] = 0.5
    frame_window: Annotated[float, _timeout(_FRAME_WINDOW)] | None = None
    seed: Annotated[int, _m("", "seed of the noise and dropout", ge=0, le=2**32 - 1)] = 0

    def __post_init__(self):
        _check_frame_window("sim", self.frame_window, self.cmd_timeout)


class MocapConfig(_Base):
    """Where poses come from when there is no sim robot.

    Bodies are matched to robots by ``mocap_body`` (a NatNet rigid-body name
    or numeric id).  A wrong ``up_axis`` gives wrong headings or "tilt"
    rejects (docs/mocap.md).  The ``topic`` default follows vrpn_client_ros;
    vrpn_mocap publishes ``vrpn_mocap/{body}/pose``.
    """

    kind: Annotated[
        Literal["none", "natnet", "ros2"],
        _m(
            "",
            "none: something else publishes the poses; natnet: OptiTrack Motive; ros2: PoseStamped "
            "on Zenoh",
        ),
    ] = "none"
    up_axis: Annotated[
        Literal["auto", "y", "z"],
        _m(
            "",
            "the source's up axis: y (Motive's default), z (Z-up; ROS REP 103), auto (y natnet, z "
            "ros2)",
        ),
    ] = "auto"
    server: Annotated[str, _m("", "the Motive server's address (natnet)")] = "127.0.0.1"
    local: Annotated[str, _m("", "this host's interface address (natnet)")] = "0.0.0.0"
    multicast: Annotated[str, _m("", "NatNet multicast group; empty for unicast")] = "239.255.42.99"
    command_port: Annotated[Port, _m("", "NatNet command port")] = 1510
    data_port: Annotated[Port, _m("", "NatNet data port")] = 1511
    topic: Annotated[
        str,
        _m(
            "",
            "Zenoh key of the PoseStamped (ros2); {body}: the robot's mocap_body",
            pattern=r"^[A-Za-z0-9_/{}]+$",
        ),
    ] = "vrpn_client_node/{body}/pose"
    frame_rate_hz: Annotated[
        Annotated[float, Meta(ge=1.0, le=1000.0)] | None,
        _m(
            "Hz",
            "PoseFrames per second the ros2 source assembles from its topics when frames are on "
            "(the tracker's capture rate); default: controller.rate_hz",
        ),
    ] = None


class AgentConfig(_Base):
    """``robot-bridge agent``, on the robot's onboard computer: it listens on
    ``listen`` with the port of ``robot``'s link, checks every frame with the
    robot's key, and drives ``base``."""

    robot: Annotated[
        RobotId | None, _m("", "the robot it serves (one of [[robots]], with a udp link)")
    ] = None
    listen: Annotated[str, _m("", "address to listen on")] = "0.0.0.0"
    base: Annotated[
        Literal["kobuki", "sim"], _m("", "kobuki over device or tcp, or sim (a simulated base)")
    ] = "kobuki"
    device: Annotated[str | None, _m("", "the Kobuki's serial port")] = None
    tcp: Annotated[
        HostPort | None, _m("", "host:port of a serial-over-TCP bridge to the Kobuki")
    ] = None
    baud: Annotated[int, _m("baud", "serial line rate", ge=1200, le=4_000_000)] = 115200
    cmd_timeout: Annotated[
        float, _timeout("without a valid frame for this long the base is stopped")
    ] = 0.5
    frame_window: Annotated[float, _timeout(_FRAME_WINDOW)] | None = None

    def __post_init__(self):
        _check_ports([self.tcp], "tcp")
        _check_frame_window("agent", self.frame_window, self.cmd_timeout)


class MirrorConfig(_Base):
    """The Rerun mirror."""

    mode: Annotated[
        Literal["record", "live", "off"],
        _m("", "record: write path; live: serve gRPC and a web viewer, and record; off: no mirror"),
    ] = "record"
    path: Annotated[str, _m("", "the recording, relative to the run folder")] = "recording.rrd"
    bind: Annotated[str, _m("", "address the live viewer serves on")] = "127.0.0.1"
    grpc_port: Annotated[Port, _m("", "gRPC port of the live stream")] = 9876
    web_port: Annotated[Port, _m("", "port of the web viewer")] = 9090
    live_rate_hz: Annotated[
        float,
        _rate(
            "rows per second per entity in the live stream (the recording keeps every message)",
            1.0,
            1000.0,
        ),
    ] = 30.0
    live_flush_interval: Annotated[
        float, _m("s", "the live stream is sent this often, one chunk per entity", ge=0.01, le=5.0)
    ] = 0.5
    live_backlog_kib: Annotated[
        int,
        _m(
            "KiB",
            "of the live stream the gRPC server keeps for a viewer that connects late (some 30 "
            "KiB a second for one robot: the default is a minute of it); a viewer replays it "
            "before it is live, so a slow one needs it small; the blueprint and static data "
            "are always kept, the recording keeps everything",
            ge=16,
            le=1048576,
        ),
    ] = 2048
    panels: Annotated[
        Annotated[list[RobotId], Meta(max_length=64)] | None,
        _m(
            "",
            "robots that get a tab of per-robot panels on the dashboard (default: every robot "
            "of up to 4, else the first; the x-y plane shows them all)",
        ),
    ] = None


class NodeRealtime(_Base):
    """How one node's process and every one of its threads are scheduled (docs/realtime.md).

    ``fifo`` and ``rr`` are the kernel's real-time policies: a runnable thread under them runs
    before every normal one; they need CAP_SYS_NICE or RLIMIT_RTPRIO >= ``priority``, and
    without it the node warns once and runs at normal priority.  A field left out keeps the
    node's default: ``[realtime.controller] priority = 30`` stays ``fifo``.
    """

    policy: Annotated[
        Literal["fifo", "rr", "other"] | None,
        _m(
            "",
            "SCHED_FIFO, SCHED_RR (real time) or SCHED_OTHER (normal, with `nice`); default: "
            "fifo on the control path, other for the mirror",
        ),
    ] = None
    priority: Annotated[
        int, _m("", "real-time priority, 1 (lowest) .. 99; ignored under other", ge=1, le=99)
    ] = 20
    nice: Annotated[
        Annotated[int, Meta(ge=-20, le=19)] | None,
        _m(
            "",
            "nice value: -20 (first) .. 19 (last), counts under other only; default: 0, the "
            "mirror 10",
        ),
    ] = None
    cpus: Annotated[
        list[Annotated[int, Meta(ge=0, le=1023)]] | None,
        _m("", "the CPUs the node may run on; default: all"),
    ] = None
    lock_memory: Annotated[
        bool,
        _m(
            "",
            "mlockall: every page resident, no page fault on the hot path (needs RLIMIT_MEMLOCK)",
        ),
    ] = False


_RT_DEFAULTS = {
    "controller": ("fifo", 0),
    "bridge": ("fifo", 0),
    "sim": ("fifo", 0),
    "mocap": ("fifo", 0),
    "agent": ("fifo", 0),
    "mirror": ("other", 10),
}


def _rt(node: str):
    policy, nice = _RT_DEFAULTS[node]
    return Annotated[
        NodeRealtime,
        _m("", f"the {node}: {policy}" + (" 20" if policy != "other" else f", nice {nice}")),
    ]


class RealtimeConfig(_Base):
    """Scheduling per node, applied by each node before it opens its Zenoh session.

    The control path (controller, bridge, the sim robot where it stands in for hardware, the
    motion-capture node, the robot's agent) is real time by default; the mirror runs last.
    Each node's table has the fields of `[realtime.<node>]`.
    """

    enabled: Annotated[
        bool, _m("", "false: every node runs as started (normal priority), nothing applied")
    ] = True
    controller: _rt("controller") = msgspec.field(default_factory=NodeRealtime)
    bridge: _rt("bridge") = msgspec.field(default_factory=NodeRealtime)
    sim: _rt("sim") = msgspec.field(default_factory=NodeRealtime)
    mocap: _rt("mocap") = msgspec.field(default_factory=NodeRealtime)
    agent: _rt("agent") = msgspec.field(default_factory=NodeRealtime)
    mirror: _rt("mirror") = msgspec.field(default_factory=NodeRealtime)

    def of(self, node: str) -> NodeRealtime | None:
        """``node``'s settings with its defaults filled in; None when disabled or for another
        process (the launcher, a tool)."""
        if not self.enabled or node not in _RT_DEFAULTS:
            return None
        rt, (policy, nice) = getattr(self, node), _RT_DEFAULTS[node]
        return msgspec.structs.replace(
            rt, policy=rt.policy or policy, nice=nice if rt.nice is None else rt.nice
        )


class Config(_Base):
    """The whole lab."""

    prefix: Annotated[Prefix, _m("", "first chunks of every key")] = "adp"
    run_dir: Annotated[
        str,
        _m(
            "",
            "where recordings, checkpoints, event logs and summaries go (a fresh sub-folder per "
            "run)",
        ),
    ] = "runs"
    zenoh: ZenohConfig = msgspec.field(default_factory=ZenohConfig)
    controller: ControllerConfig = msgspec.field(default_factory=ControllerConfig)
    bridge: BridgeConfig = msgspec.field(default_factory=BridgeConfig)
    sim: SimConfig = msgspec.field(default_factory=SimConfig)
    mirror: MirrorConfig = msgspec.field(default_factory=MirrorConfig)
    mocap: MocapConfig = msgspec.field(default_factory=MocapConfig)
    agent: AgentConfig = msgspec.field(default_factory=AgentConfig)
    realtime: RealtimeConfig = msgspec.field(default_factory=RealtimeConfig)
    fleet: FleetConfig = msgspec.field(default_factory=FleetConfig)
    robots: Annotated[
        list[RobotConfig],
        _m(
            "",
            "the robots: see [[robots]]; a [fleet] appends its own",
            min_length=1,
            max_length=MAX_ROBOTS,
        ),
    ] = msgspec.field(default_factory=lambda: [RobotConfig(id="qbot1")])

    def __post_init__(self):
        if self.controller.mode == "service" and (
            self.fleet.frames == "on" or self.fleet.per_robot_keys == "off"
        ):
            raise ValueError(
                "missions (controller.mode = 'service') run on the per-robot keys: set "
                "fleet.frames = 'off' or 'auto' and fleet.per_robot_keys 'on' or 'auto' - at "
                "`$.fleet`"
            )
        if self.use_frames() and (self.controller.roles or self.controller.standby_for):
            raise ValueError(
                "failover (controller.roles, standby_for) runs on the per-robot keys: set "
                "fleet.frames = 'off' for a lab with standbys - at `$.fleet`"
            )
        ids = [r.id for r in self.robots]
        if len(set(ids)) != len(ids):
            raise ValueError(f"robot ids must be unique, got {ids}")
        ports = [(r.link.host, r.link.port) for r in self.robots if r.link.kind == "udp"]
        if len(set(ports)) != len(ports):
            raise ValueError("two robots share one link address")
        if self.controller.trajectory == "csv" and not self.controller.trajectory_file:
            raise ValueError("trajectory = 'csv' needs trajectory_file - at `$.controller`")
        if self.sim.enabled and self.mocap.kind != "none":
            raise ValueError(
                "the sim robot publishes the poses: set sim.enabled = false to use "
                "mocap - at `$.mocap`"
            )
        if self.mirror.panels is not None and not set(self.mirror.panels) <= set(ids):
            raise ValueError(
                f"mirror.panels {self.mirror.panels} names robots not in {ids} - at `$.mirror`"
            )
        for r in [self.controller, *self.controller.roles]:
            bad = [x for x in (*r.owns, *r.standby_for) if x != "*" and x not in ids]
            if bad:
                raise ValueError(
                    f"controller {r.name}: robots {bad} are not in the config's robots {ids} "
                    "- at `$.controller`"
                )
        if self.controller.roles:
            for rid in ids:
                owners = [r.name for r in self.controller.roles if rid in r.owns or "*" in r.owns]
                if len(owners) > 1:
                    raise ValueError(
                        f"robot {rid} is owned by {owners} at start: one owner per robot "
                        "- at `$.controller.roles`"
                    )
        if self.agent.robot is not None and self.agent.robot not in ids:
            raise ValueError(
                f"agent.robot {self.agent.robot!r} is not one of the robots {ids} - at `$.agent`"
            )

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
        """The sim robot's start pose: its own ``x0`` or the scenario's, moved by its offset."""
        x, y, th = robot.x0 if robot.x0 is not None else SCENARIOS[self.controller.scenario].x0
        return (x + robot.offset[0], y + robot.offset[1], th)

    def use_frames(self) -> bool:
        """Whether poses and commands go as PoseFrame / CommandFrame (``fleet.frames``).

        ``auto``: for more than one robot, or when ``per_robot_keys`` is off."""
        f = self.fleet.frames
        return f == "on" or (
            f == "auto"
            and self.controller.mode == "run"  # missions run on the per-robot keys
            and (len(self.robots) > 1 or self.fleet.per_robot_keys == "off")
        )

    def per_robot_keys(self) -> bool:
        """Whether the per-robot pose and wheels/cmd keys are used (``fleet.per_robot_keys``).

        ``auto``: for one robot, or when frames are off."""
        f = self.fleet.per_robot_keys
        return f == "on" or (f == "auto" and (len(self.robots) == 1 or not self.use_frames()))

    def duration(self) -> float:
        """Trajectory length, s: the configured one or the scenario's (60 s)."""
        if self.controller.duration is not None:
            return self.controller.duration
        return SCENARIOS[self.controller.scenario].duration


_LINK_KINDS = {"udp": UdpLinkConfig, "kobuki": KobukiLinkConfig, "ros2": Ros2LinkConfig}


def _check_links(raw) -> None:
    """Give a link without ``kind`` the default ``udp``; refuse a field of another kind, naming
    both.

    ``raw`` is the decoded TOML (plain dicts and lists), changed in place.
    """
    robots = raw.get("robots") if isinstance(raw, dict) else None
    for i, r in enumerate(robots if isinstance(robots, list) else ()):
        link = r.get("link") if isinstance(r, dict) else None
        if not isinstance(link, dict):
            continue
        link.setdefault("kind", "udp")
        own = _LINK_KINDS.get(link["kind"]) if isinstance(link["kind"], str) else None
        if own is None:
            continue  # msgspec names the bad kind
        for f in link:
            if f == "kind" or f in own.__struct_fields__:
                continue
            other = [k for k, c in _LINK_KINDS.items() if f in c.__struct_fields__]
            if other:
                raise msgspec.ValidationError(
                    f"`{f}` is a field of a {' or '.join(other)} link, not of a {link['kind']} "
                    f"link "
                    f"- at `$.robots[{i}].link`"
                )


def _at(e: msgspec.ValidationError, where: str) -> str:
    """msgspec's message for a value decoded alone, with its path put under ``where``."""
    msg = str(e)
    if "- at `$" in msg:
        return msg.replace("- at `$", f"- at `{where}", 1)
    return f"{msg} - at `{where}`"


def _expand_fleet(raw, robots: int | None) -> None:
    """Append the ``[fleet]``'s robots to ``raw["robots"]`` (in place); ``robots`` overrides
    ``fleet.count``.

    Raises msgspec.ValidationError (a bad ``[fleet]`` field, path under ``$.fleet``) or
    ConfigError (``robots`` without a ``[fleet]``).
    """
    fleet = raw.get("fleet") if isinstance(raw, dict) else None
    if robots is not None:
        if not isinstance(fleet, dict):
            raise ConfigError(
                "--robots needs a [fleet] table in the config (see deploy/fleet-sim.toml)"
            )
        fleet["count"] = robots
    if not isinstance(fleet, dict):
        return
    if isinstance(fleet.get("link"), dict):
        fleet["link"].setdefault("kind", "udp")
    try:
        fc = msgspec.convert(fleet, type=FleetConfig)
    except msgspec.ValidationError as e:
        raise msgspec.ValidationError(_at(e, "$.fleet")) from None
    if fc.count == 0:
        return
    explicit = raw.get("robots", [])
    if not isinstance(explicit, list):
        return  # msgspec names the bad type
    if len(explicit) + fc.count > MAX_ROBOTS:
        raise msgspec.ValidationError(
            f"{len(explicit)} [[robots]] and fleet.count = {fc.count} make "
            f"{len(explicit) + fc.count} robots, more than {MAX_ROBOTS} - at `$.fleet.count`"
        )
    raw["robots"] = explicit + fc.robots()


def decode_config(text: bytes | str, source: str = "<config>", robots: int | None = None) -> Config:
    """Decode and validate a config; ConfigError names ``source`` and the field.

    ``robots`` overrides ``fleet.count`` (``adp-service --robots N``); the config must then have
    a ``[fleet]`` table.
    """
    try:
        raw = msgspec.toml.decode(text)
    except msgspec.DecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    try:
        _check_links(raw)
        try:
            _expand_fleet(raw, robots)
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None
        cfg = msgspec.convert(raw, type=Config)
    except msgspec.ValidationError as e:
        raise ConfigError(f"{source}: {e}") from None
    try:
        cfg.gains()
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
    return cfg


def default_config_path() -> Path:
    """The embedded default config (the same file as ``deploy/sim.toml``)."""
    return Path(__file__).with_name("sim_default.toml")


def load_config(path: str | Path | None, robots: int | None = None) -> Config:
    """Load ``path``, or the embedded sim default when ``path`` is None; ``robots`` overrides
    ``fleet.count`` (see :func:`decode_config`)."""
    p = Path(path) if path is not None else default_config_path()
    return decode_config(read_file(p, "config file"), str(p), robots)


def read_file(path: str | Path, what: str) -> bytes:
    """The bytes of ``path``; a :class:`ConfigError` naming ``what`` and the path when it is
    missing (``{what} not found: {path}``) or unreadable (``cannot read {what} {path}: why``)."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{what} not found: {path}") from None
    except OSError as e:
        raise ConfigError(f"cannot read {what} {path}: {e.strerror}") from None


def _metas(t) -> list:
    """Every msgspec.Meta on ``t``, outer ones first, through ``| None``."""
    import typing

    out = []
    if typing.get_origin(t) is typing.Annotated:
        base, *meta = typing.get_args(t)
        out += [m for m in meta if isinstance(m, msgspec.Meta)]
        out += _metas(base)
    elif typing.get_origin(t) is Union or str(typing.get_origin(t)) == "<class 'types.UnionType'>":
        for a in typing.get_args(t):
            out += _metas(a)
    return out


def _type_name(t) -> str:
    import typing

    origin = typing.get_origin(t)
    if origin is typing.Annotated:
        base, *meta = typing.get_args(t)
        name = _type_name(base)
        bounds = []
        for m in meta:
            if isinstance(m, msgspec.Meta):
                for attr, sym in (
                    ("gt", ">"),
                    ("ge", ">="),
                    ("lt", "<"),
                    ("le", "<="),
                    ("min_length", "len >="),
                    ("max_length", "len <="),
                ):
                    v = getattr(m, attr)
                    if v is not None:
                        bounds.append(f"{sym} {v:g}" if isinstance(v, float) else f"{sym} {v}")
                if m.pattern:
                    bounds.append("pattern")
        return f"{name} ({', '.join(bounds)})" if bounds else name
    if origin is Literal:
        return " \\| ".join(repr(a).replace("'", '"') for a in typing.get_args(t))
    if origin in (typing.Union,) or str(origin) == "<class 'types.UnionType'>":
        args = typing.get_args(t)
        if all(isinstance(a, type) and issubclass(a, _Link) for a in args):
            return "one of " + ", ".join(a.__name__ for a in args)
        return " or ".join(_type_name(a) for a in args)
    if origin is tuple:
        return "[" + ", ".join(_type_name(a) for a in typing.get_args(t)) + "]"
    if origin in (list, dict):
        return f"{origin.__name__}[{', '.join(_type_name(a) for a in typing.get_args(t))}]"
    if t is type(None):
        return "none"
    return getattr(t, "__name__", str(t))


def _unit_and_description(t) -> tuple[str, str]:
    """The field's unit and description from the outermost Meta that has them."""
    unit = next((m.extra["unit"] for m in _metas(t) if m.extra and m.extra.get("unit")), "")
    desc = next((m.description for m in _metas(t) if m.description), "")
    return unit, desc.replace("|", "\\|")


def config_reference() -> str:
    """Markdown reference of every config table and field, generated from the Structs themselves.

    Units and descriptions come from each field's ``Meta(description=..., extra={"unit": ...})``;
    the tables from the core (gains, limits, geometry) keep theirs in the docstring above the table.
    """
    import inspect
    import typing

    tables = [
        ("(top level)", Config),
        ("[zenoh]", ZenohConfig),
        ("[zenoh.routers.<name>]", RouterSpec),
        ("[controller]", ControllerConfig),
        ("[controller.adp]", ADPGains),
        ("[controller.bc]", BCGains),
        ("[controller.nh]", NHGains),
        ("[[controller.roles]]", ControllerRole),
        ("[bridge]", BridgeConfig),
        ("[sim]", SimConfig),
        ("[mirror]", MirrorConfig),
        ("[mocap]", MocapConfig),
        ("[agent]", AgentConfig),
        ("[fleet]", FleetConfig),
        ("[[robots]]", RobotConfig),
        ('[robots.link] kind = "udp"', UdpLinkConfig),
        ('[robots.link] kind = "kobuki"', KobukiLinkConfig),
        ('[robots.link] kind = "ros2"', Ros2LinkConfig),
        ("[robots.limits]", Limits),
        ("[robots.drive]", DiffDrive),
        ("[realtime]", RealtimeConfig),
        ("[realtime.<node>]", NodeRealtime),
    ]
    out = [
        "# Configuration reference",
        "",
        "Generated from `adp_service/config.py` by `python -m adp_service.config`; "
        "the tests check it is current.",
        "Every field is optional unless marked required; unknown fields are refused, and so is "
        "a number "
        "outside its bounds.",
        "`[controller.adp]` and `[controller.bc]` override the gains of `controller.scenario` "
        "field by "
        "field; `[controller.nh]` sets",
        "the variant's (the same for both scenarios). `[robots.link]` has the fields of its "
        "`kind` only "
        "(default `udp`).",
        "",
    ]
    for title, cls in tables:
        out += [
            f"## {title}",
            "",
            inspect.cleandoc(cls.__doc__ or ""),
            "",
            "| field | type | unit | default | description |",
            "|---|---|---|---|---|",
        ]
        info = msgspec.inspect.type_info(cls)
        hints = typing.get_type_hints(cls, include_extras=True)
        if issubclass(cls, _Link):
            default = '`"udp"`' if info.tag == "udp" else "**required**"
            out.append(f'| `kind` | "{info.tag}" |  | {default} | the tag: picks this table |')
        for f in info.fields:
            if f.name in ("adp", "bc") and cls is ControllerConfig:
                default = "the scenario's gains"
            elif f.required:
                default = "**required**"
            elif f.default is not msgspec.NODEFAULT:
                default = f"`{json_default(f.default)}`"
            else:
                default = f"`{json_default(f.default_factory())}`"
            h = hints[f.name]
            if isinstance(h, type) and issubclass(h, msgspec.Struct):
                default = "see its table"
            unit, desc = _unit_and_description(h)
            out.append(f"| `{f.name}` | {_type_name(h)} | {unit} | {default} | {desc} |")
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
