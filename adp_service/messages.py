"""Messages on the Zenoh keys: msgspec Structs encoded as msgpack arrays.

Every message starts with the same header: a tag naming its type, the
schema version, the robot id, a sequence number and the send time (Unix
seconds).  Every float is bounded, so NaN, infinities and absurd values such
as 1e308 are refused at decode time with a message naming the field.
``docs/protocol.md`` documents each field and key.

Use :func:`encode` and :func:`decode`; the encoder and decoder are built once.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, TypeVar

import msgspec

__all__ = [
    "SCHEMA_VERSION",
    "Pose",
    "Reference",
    "WheelCommand",
    "PoseFrame",
    "CommandFrame",
    "check_frame",
    "ControllerState",
    "Handover",
    "LinkStats",
    "Event",
    "MissionFollow",
    "MissionPause",
    "MissionResume",
    "MissionStop",
    "MissionStatus",
    "MissionRequest",
    "MissionReply",
    "MissionFeedback",
    "MissionResult",
    "MISSION_STATES",
    "decode_request",
    "Message",
    "MessageRejected",
    "encode",
    "decode",
    "decode_as",
    "check_header",
    "check_times",
    "MAX_FUTURE",
]

SCHEMA_VERSION = 1

Meta = msgspec.Meta
RobotId = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,32}$")]
Seq = Annotated[int, Meta(ge=0, le=2**62)]
Stamp = Annotated[float, Meta(ge=0.0, le=1e10)]
"""Unix time, seconds."""
Coord = Annotated[float, Meta(ge=-1e4, le=1e4)]
"""A lab coordinate, metres (10 km either way is already absurd)."""
Angle = Annotated[float, Meta(ge=-1e4, le=1e4)]
"""An angle, radians (unwrapped headings allowed)."""
Speed = Annotated[float, Meta(ge=-1e3, le=1e3)]
"""A velocity, m/s, rad/s or wheel rad/s."""
Value = Annotated[float, Meta(ge=-1e12, le=1e12)]
"""Any other bounded finite float."""
NonNeg = Annotated[float, Meta(ge=0.0, le=1e12)]
Text = Annotated[str, Meta(max_length=512)]


class _Header(
    msgspec.Struct,
    array_like=True,
    frozen=True,
    gc=False,
    tag_field="type",
    forbid_unknown_fields=True,
):
    schema: Annotated[int, Meta(ge=0, le=255)]
    robot: RobotId
    seq: Seq
    stamp: Stamp


class Pose(_Header, tag="pose", frozen=True):
    """A measured robot pose, as a motion-capture system reports it.

    ``capture_time`` is when the source captured it (Unix s); ``stamp`` when
    it was sent.  x, y in metres, theta in radians.
    """

    x: Coord
    y: Coord
    theta: Angle
    capture_time: Stamp


class Reference(_Header, tag="reference", frozen=True):
    """The reference the controller tracks, at trajectory time ``t`` (s since start)."""

    t: NonNeg
    x: Coord
    y: Coord
    theta: Angle
    v: Speed
    w: Speed


class WheelCommand(_Header, tag="cmd", frozen=True):
    """A wheel-speed command: left and right wheel in rad/s, and the (v m/s, w rad/s) it came from.

    ``stop`` asks for zero speed whatever the wheel fields say.
    ``pose_time`` is the capture time of the pose the command answers
    (0 for commands not made from a pose), for end-to-end latency.
    """

    w_left: Speed
    w_right: Speed
    v: Speed
    w: Speed
    stop: bool
    pose_time: Stamp
    owner: Annotated[str, Meta(max_length=32)] = ""
    epoch: Annotated[int, Meta(ge=0, le=2**62)] = 0


MAX_BODIES = 4096
"""Bodies one frame may carry."""
Ids = Annotated[list[RobotId], Meta(max_length=MAX_BODIES)]
Coords = Annotated[list[Coord], Meta(max_length=MAX_BODIES)]
Angles = Annotated[list[Angle], Meta(max_length=MAX_BODIES)]
Speeds = Annotated[list[Speed], Meta(max_length=MAX_BODIES)]
Flags = Annotated[list[bool], Meta(max_length=MAX_BODIES)]


class PoseFrame(_Header, tag="pose_frame", frozen=True):
    """One motion-capture frame: every body the source tracks, captured together.

    Columnar: ``ids[i]`` is at (``x[i]``, ``y[i]``, ``theta[i]``) when ``valid[i]`` (a body the
    system lost this frame is sent with ``valid`` false and its last coordinates). ``robot`` in
    the header names the source (``mocap``, ``sim``); ``frame`` is the source's frame number and
    ``capture_time`` (Unix s) is when the frame was captured. Published on
    ``{prefix}/mocap/frame``. Every column has one entry per id (:func:`check_frame`).
    """

    frame: Seq
    capture_time: Stamp
    ids: Ids
    x: Coords
    y: Coords
    theta: Angles
    valid: Flags


class CommandFrame(_Header, tag="cmd_frame", frozen=True):
    """Wheel commands for the robots one bridge serves, answering one pose frame.

    Columnar like :class:`PoseFrame`: robot ``ids[i]`` gets ``w_left[i]``, ``w_right[i]`` (wheel
    rad/s) from (``v[i]`` m/s, ``w[i]`` rad/s), or zero speed when ``stop[i]``. ``robot`` in the
    header names the bridge; ``pose_frame`` and ``pose_time`` are the frame number and capture
    time of the frame answered (0 for commands not made from a frame); ``owner`` and ``epoch``
    name the controller that sent it and its ownership epoch. Published on
    ``{prefix}/bridges/{bridge}/cmd``.
    """

    pose_frame: Seq
    pose_time: Stamp
    ids: Ids
    w_left: Speeds
    w_right: Speeds
    v: Speeds
    w: Speeds
    stop: Flags
    owner: Annotated[str, Meta(max_length=32)] = ""
    epoch: Annotated[int, Meta(ge=0, le=2**62)] = 0


def check_frame(msg: PoseFrame | CommandFrame) -> None:
    """Reject a frame whose columns are not all as long as ``ids``, or that names a body twice
    (reason ``frame``)."""
    cols = (
        ("x", "y", "theta", "valid")
        if isinstance(msg, PoseFrame)
        else ("w_left", "w_right", "v", "w", "stop")
    )
    n = len(msg.ids)
    for c in cols:
        if len(getattr(msg, c)) != n:
            raise MessageRejected("frame", f"{c} has {len(getattr(msg, c))} entries for {n} ids")
    if len(set(msg.ids)) != n:
        raise MessageRejected("frame", "an id appears twice in the frame")


class ControllerState(_Header, tag="state", frozen=True):
    """The controller's view of one robot after a step.

    ``z`` tracking error (m, m, rad); ``u`` command (v, w) after limits;
    ``W`` critic weights; ``Jc``, ``Je`` running costs since the start;
    ``latency_ms`` pose receipt to command publication; ``mode`` one of
    ``tracking``, ``stale`` (pose too old: stopped, weights frozen), ``idle``.
    """

    t: NonNeg
    law: Annotated[str, Meta(max_length=32)]
    mode: Literal["tracking", "stale", "idle", "done"]
    z: tuple[Value, Value, Value]
    u: tuple[Speed, Speed]
    W: Annotated[list[Value], Meta(max_length=64)]
    Jc: NonNeg
    Je: NonNeg
    latency_ms: NonNeg


Name = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,32}$")]
"""A controller's name (the ``owner`` of a robot)."""
Triple = tuple[Value, Value, Value]


class Handover(_Header, tag="handover", frozen=True):
    """What a robot's owner publishes so that a standby can continue where it stops.

    Published by the owner ``owner`` (priority ``priority``) at ``controller.handover_rate_hz``
    on ``{prefix}/robots/{id}/handover`` and answered by its queryable there. ``epoch`` is the
    ownership epoch its commands carry. ``t`` is the trajectory time (s) reached at the pose
    captured at ``pose_time`` (Unix s); ``W`` the critic weights, ``u`` the last command (v
    m/s, w rad/s); ``Jc``, ``Je`` the cost integrals and ``e_last`` the last error cost rate
    (None before the first step). The ``m_*`` fields carry the running summary (settle time
    and the period costs), so the standby's figures cover the whole run: ``m_n`` steps,
    ``m_first`` and ``m_prev`` (t, Jc, Je) samples, ``m_err`` the last error norm, ``m_at``
    (boundary, Jc, Je) for the period boundaries passed, ``m_flags`` (never above the
    threshold, above at the last step) and ``m_settle``.
    """

    owner: Name
    priority: Annotated[int, Meta(ge=0, le=1000)]
    epoch: Annotated[int, Meta(ge=1, le=2**62)]
    law: Annotated[str, Meta(max_length=32)]
    mode: Literal["tracking", "stale", "idle", "done"]
    t: NonNeg
    pose_time: Stamp
    W: Annotated[list[Value], Meta(max_length=64)]
    u: tuple[Speed, Speed]
    Jc: NonNeg
    Je: NonNeg
    e_last: NonNeg | None
    m_n: Annotated[int, Meta(ge=0, le=2**62)]
    m_first: Triple | None
    m_prev: Triple | None
    m_err: NonNeg | None
    m_at: Annotated[list[Triple], Meta(max_length=16)]
    m_flags: tuple[bool, bool]
    m_settle: NonNeg | None


class LinkStats(_Header, tag="link", frozen=True):
    """What the bridge saw on the robot's wireless link since it started.

    Frames sent and acknowledged, frames lost (no reply within the
    timeout), replies rejected, and round-trip times in milliseconds.
    """

    sent: Annotated[int, Meta(ge=0)]
    acked: Annotated[int, Meta(ge=0)]
    lost: Annotated[int, Meta(ge=0)]
    rejected: Annotated[int, Meta(ge=0)]
    loss: Annotated[float, Meta(ge=0.0, le=1.0)]
    rtt_ms_last: NonNeg
    rtt_ms_p50: NonNeg
    rtt_ms_p99: NonNeg
    odom_x: Coord = 0.0
    odom_y: Coord = 0.0
    odom_theta: Angle = 0.0


class Event(_Header, tag="event", frozen=True):
    """Something a person watching should know: a stale pose, a stop, a reject, a restart."""

    node: Annotated[str, Meta(max_length=32)]
    level: Literal["debug", "info", "warn", "error"]
    kind: Annotated[str, Meta(max_length=32)]
    text: Text


# --- missions: requests on the queryable {prefix}/robots/{id}/mission, its replies, feedback and
# results (docs/protocol.md, "Missions"); the header's ``robot`` is the robot the mission is for.

MissionId = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_.:-]{1,64}$")]
"""A mission's name, chosen by the client (``ctl`` makes one from the time)."""
MissionIdOrNone = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_.:-]{0,64}$")]
MAX_CSV = 262_144
"""Characters of an inline CSV profile (about 5000 rows)."""
MAX_WAYPOINTS = 1000
Duration = Annotated[float, Meta(ge=0.0, le=86400.0)]
"""A time span or trajectory time, s (one day at most)."""
MissionStateName = Literal["idle", "following", "paused", "done", "failed"]
MISSION_STATES: tuple[str, ...] = ("idle", "following", "paused", "done", "failed")
Reason = Annotated[str, Meta(max_length=32)]


class MissionFollow(_Header, tag="follow", frozen=True):
    """Follow a trajectory: exactly one of ``trajectory`` (a name), ``csv`` (a profile's text,
    header ``t,x,y[,theta,v,w]``) and ``waypoints`` ((x m, y m, speed m/s) each, driven in
    straight legs from the robot's pose, turning in place between legs).

    ``start``: ``lead_in`` (default: a short turn-drive-turn from the robot's pose to the
    trajectory's pose at ``t_offset``), ``here`` (the trajectory moved rigidly so that its pose at
    ``t_offset`` is the robot's) or ``absolute`` (as given). ``t_offset`` (s): begin at this
    trajectory time. ``duration`` (s): 0 for the trajectory's own length. ``start_at`` (Unix s):
    hold still until then, 0 for at once. ``law``: "" for the configured law, or one of
    ``[controller] mission_laws`` (with the configured gains; each law keeps its own weights).
    ``replace``: take over from a running or paused mission, which ends as ``replaced``.
    """

    mission: MissionId
    trajectory: Literal["", "paper-sim", "paper-exp", "figure-eight"] = ""
    csv: Annotated[str, Meta(max_length=MAX_CSV)] = ""
    waypoints: Annotated[list[tuple[Coord, Coord, Speed]], Meta(max_length=MAX_WAYPOINTS)] = []
    start: Literal["lead_in", "here", "absolute"] = "lead_in"
    t_offset: Duration = 0.0
    duration: Duration = 0.0
    start_at: Stamp = 0.0
    law: Annotated[str, Meta(max_length=32)] = ""
    replace: bool = False


class MissionPause(_Header, tag="pause", frozen=True):
    """Pause the running mission: zero command, weights frozen, trajectory clock held."""


class MissionResume(_Header, tag="resume", frozen=True):
    """Resume a paused mission where it was."""


class MissionStop(_Header, tag="stop", frozen=True):
    """End the running or paused mission (result ``stopped``) and hold still."""


class MissionStatus(_Header, tag="status", frozen=True):
    """Ask for the robot's mission state; changes nothing."""


MissionRequest = MissionFollow | MissionPause | MissionResume | MissionStop | MissionStatus


class MissionReply(_Header, tag="mission_reply", frozen=True):
    """The answer to one request: ``accepted``, or ``reason`` (a short code, e.g. ``busy``,
    ``bad_trajectory``, ``unknown_robot``) and ``detail`` (one line for a person); then the robot's
    mission state after the request (as in :class:`MissionFeedback`)."""

    accepted: bool
    reason: Reason
    detail: Text
    mission: MissionIdOrNone
    state: MissionStateName
    progress: Annotated[float, Meta(ge=0.0, le=1.0)]
    error: NonNeg


class MissionFeedback(_Header, tag="mission_state", frozen=True):
    """A robot's mission state, at a few Hz on ``{prefix}/robots/{id}/mission/state``.

    ``t`` trajectory time (s) of ``length`` (s), ``progress`` = t / length; ``error`` |z| (m, rad
    mixed, as the paper's norm); ``Jc``, ``Je`` the mission's costs so far; ``why`` says why a
    mission failed or how it ended.
    """

    mission: MissionIdOrNone
    state: MissionStateName
    why: Text
    t: Duration
    length: Duration
    progress: Annotated[float, Meta(ge=0.0, le=1.0)]
    error: NonNeg
    Jc: NonNeg
    Je: NonNeg


class MissionResult(_Header, tag="mission_result", frozen=True):
    """A mission's end, once, on ``{prefix}/robots/{id}/mission/result``.

    ``outcome``: ``completed``, ``stopped``, ``replaced`` or ``failed`` (``why`` says why).
    ``t_end`` the trajectory time reached (s), ``lead_in`` the lead-in's length within it (s),
    ``Jc``, ``Je`` the indexes over the whole mission, ``settle_s`` the settle time (s, |z| below
    0.05 from then on; None: never), ``final_err`` the last |z|, ``W`` the final weights and
    ``law`` the law that followed it.
    """

    mission: MissionId
    outcome: Literal["completed", "stopped", "replaced", "failed"]
    why: Text
    t_end: Duration
    length: Duration
    lead_in: Duration
    Jc: NonNeg
    Je: NonNeg
    settle_s: Duration | None
    final_err: NonNeg
    steps: Annotated[int, Meta(ge=0, le=2**62)]
    W: Annotated[list[Value], Meta(max_length=64)]
    law: Annotated[str, Meta(max_length=32)] = ""


Message = (
    Pose
    | Reference
    | WheelCommand
    | PoseFrame
    | CommandFrame
    | ControllerState
    | Handover
    | LinkStats
    | Event
    | MissionFeedback
    | MissionResult
)

_enc = msgspec.msgpack.Encoder()
_dec = msgspec.msgpack.Decoder(Message)
_typed: dict[type, msgspec.msgpack.Decoder[Any]] = {
    cls: msgspec.msgpack.Decoder(cls)
    for cls in (
        Pose,
        Reference,
        WheelCommand,
        PoseFrame,
        CommandFrame,
        ControllerState,
        Handover,
        LinkStats,
        Event,
        MissionReply,
        MissionFeedback,
        MissionResult,
    )
}
_req_dec = msgspec.msgpack.Decoder(MissionRequest)
_M = TypeVar("_M", bound=_Header)


class MessageRejected(ValueError):
    """A payload that is not a valid message; ``reason`` is a short category for counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def encode(msg: Message) -> bytes:
    """Encode a message to msgpack bytes."""
    return _enc.encode(msg)


def _decoded(dec: msgspec.msgpack.Decoder[Any], data: bytes) -> Any:
    """``dec.decode(data)``, its errors as :class:`MessageRejected` (``invalid``, ``malformed``)."""
    try:
        return dec.decode(data)
    except msgspec.ValidationError as e:
        raise MessageRejected("invalid", str(e)) from None
    except msgspec.DecodeError as e:
        raise MessageRejected("malformed", str(e)) from None


def _check_schema(msg: _M) -> _M:
    if msg.schema != SCHEMA_VERSION:
        raise MessageRejected("schema", f"schema version {msg.schema}, expected {SCHEMA_VERSION}")
    return msg


def decode(data: bytes) -> Message:
    """Decode any message; raises :class:`MessageRejected` with the reason and msgspec's located
    detail."""
    msg: Message = _decoded(_dec, data)
    return _check_schema(msg)


def decode_as(cls: type[_M], data: bytes) -> _M:
    """Decode a message that must be of type ``cls`` (a wrong type is rejected)."""
    msg: _M = _decoded(_typed[cls], data)
    return _check_schema(msg)


MAX_FUTURE = 0.5
"""Seconds a stamp may lie ahead of the receiver's clock (clock skew between hosts)."""


def check_times(msg: Message, now: float, max_age: float, max_future: float = MAX_FUTURE) -> None:
    """Reject a message stamped (a Pose: or captured) outside ``[now - max_age, now + max_future]``.

    The window the controller applies (``max_pose_age``), for a reader of any message type;
    ``now`` and the stamps are Unix seconds.  Reasons ``future`` and ``stale``.
    """
    for what, t in (("stamped", msg.stamp), ("captured", getattr(msg, "capture_time", None))):
        if t is None:
            continue
        if t > now + max_future:
            raise MessageRejected("future", f"{what} {t - now:.3f} s in the future")
        if t < now - max_age:
            raise MessageRejected("stale", f"{what} {now - t:.3f} s ago (limit {max_age} s)")


def check_header(
    msg: Message, robot: str, now: float, max_age: float, max_future: float = 0.5
) -> None:
    """Reject a message for another robot, or stamped too far in the past or future.

    ``now`` and the stamp are Unix seconds; ``max_age`` and ``max_future`` in seconds.
    """
    if msg.robot != robot:
        raise MessageRejected("robot", f"robot id {msg.robot!r} on the key of {robot!r}")
    if msg.stamp > now + max_future:
        raise MessageRejected("future", f"stamped {msg.stamp - now:.3f} s in the future")
    if msg.stamp < now - max_age:
        raise MessageRejected("stale", f"stamped {now - msg.stamp:.3f} s ago (limit {max_age} s)")


def decode_request(data: bytes) -> MissionRequest:
    """Decode a mission request (any of :data:`MissionRequest`); raises :class:`MessageRejected`
    (``malformed``, ``invalid``, ``schema``) naming what is wrong."""
    msg: MissionRequest = _decoded(_req_dec, data)
    return _check_schema(msg)
