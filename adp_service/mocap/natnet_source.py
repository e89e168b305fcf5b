"""Rigid bodies from an OptiTrack Motive server over NatNet (UDP), to Pose messages.

:class:`NatNetClient` is the socket part, modelled on the SDK's
PacketClient: a command socket on an ephemeral port of ``mocap.local``
sends ``NAT_CONNECT`` to ``server:command_port`` (every second until the
server-info answer names the NatNet version), asks for the model
definitions (rigid-body names), and in unicast sends ``NAT_KEEPALIVE``
every :data:`KEEPALIVE` seconds; the server then sends the frames of data
to that same socket.  In multicast (``mocap.multicast`` a group address)
the frames arrive on a second socket bound to ``data_port`` that joined the
group on the ``mocap.local`` interface (several clients on one host can
share the port).  Only datagrams from the server's address are read; the
others are refused (``source``).  Everything runs in the thread that calls
:meth:`NatNetClient.run`, waking at least every 20 ms, so ``stop`` ends it
promptly; :meth:`NatNetClient.close` closes the sockets.

:class:`NatNetSource` turns frames into poses: it matches bodies to robots
(``robots.mocap_body`` all digits: the streaming ID; otherwise the rigid
body's name in Motive, default the robot id), skips untracked bodies,
projects the others on the floor (:func:`~adp_service.mocap.frames.floor_pose`
with the configured up axis) and maps the frame's capture time to Unix time
(with frames on, it also publishes the frame as one PoseFrame: see :class:`NatNetSource`):

* ``mid_exposure`` (NatNet 3.0+, when the server measures it):
  ``CameraMidExposureTimestamp / HighResClockFrequency`` on the server's
  clock, mapped with a :class:`~adp_service.mocap.clock.ServerClock` fed by
  ``TransmitTimestamp`` and the arrival time;
* ``data_received``: the same with ``CameraDataReceivedTimestamp`` when the
  mid-exposure stamp is 0 (later than the exposure by the cameras' latency);
* ``software``: the frame's ``fTimestamp`` (s since Motive started) when no
  host-tick stamps or clock frequency are there; the offset then also
  absorbs Motive's smallest processing latency, so capture times are late
  by that much (a few ms).
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable

from adp_service.config import ConfigError, MocapConfig, RobotConfig

from . import natnet as nn
from .clock import ServerClock
from .frames import Rejected, UpAxis, floor_pose

__all__ = ["NatNetClient", "NatNetSource", "KEEPALIVE", "body_targets"]

KEEPALIVE = 0.1
"""Unicast keep-alive period, s.  The SDK's PacketClient sends one before every read of its command
socket (so once per frame while streaming); Motive's own timeout is not documented."""

CONNECT_RETRY = 1.0
"""Seconds between NAT_CONNECT attempts until the server answers, and while frames stay away."""

MODELDEF_RETRY = 1.0
"""At most one NAT_REQUEST_MODELDEF per this many seconds."""

SILENCE = 2.0
"""Seconds without a frame after which the silence is reported and the client connects again."""

_RECV = 65536


def _resolve(host: str, what: str) -> str:
    try:
        return socket.gethostbyname(host)
    except (socket.gaierror, UnicodeError) as e:
        raise ConfigError(f"{what} {host!r} does not resolve to an IPv4 address ({e})") from None


def _is_multicast(addr: str) -> bool:
    try:
        first = int(socket.inet_aton(addr)[0])
    except OSError:
        return False
    return 224 <= first <= 239 and addr.count(".") == 3


class NatNetClient:
    """One NatNet client connection.  Not thread-safe: one thread calls :meth:`run`.

    Parameters
    ----------
    server, command_port, data_port : str, int, int
        The server's address and ports.
    multicast : str or None
        Multicast group of the frames, or None for unicast.
    local : str
        Local interface address (``0.0.0.0``: any; name the LAN interface on a
        multi-homed host so the group is joined there).
    on_frame : callable
        ``on_frame(frame, t_rx)``: a parsed :class:`~adp_service.mocap.natnet.Frame`
        and its arrival time (Unix s).
    on_reject : callable
        ``on_reject(reason, detail)`` for a datagram that is refused.
    on_event : callable
        ``on_event(kind, text, level)`` for things a person should know.
    on_models : callable, optional
        ``on_models(defs)`` when new model definitions arrive.
    """

    def __init__(
        self,
        server: str,
        command_port: int,
        data_port: int,
        multicast: str | None,
        local: str,
        on_frame: Callable,
        on_reject: Callable,
        on_event: Callable,
        on_models: Callable | None = None,
    ):
        self.server = _resolve(server, "mocap.server")
        self.local = _resolve(local, "mocap.local")
        if multicast is not None and not _is_multicast(multicast):
            raise ConfigError(
                f"mocap.multicast {multicast!r} is not an IPv4 multicast group (224.0.0.0 to "
                "239.255.255.255); leave it empty for unicast"
            )
        self.command_port = command_port
        self.data_port = data_port
        self.multicast = multicast
        self.on_frame, self.on_reject, self.on_event, self.on_models = (
            on_frame,
            on_reject,
            on_event,
            on_models,
        )
        self.cmd: socket.socket | None = None
        self.data: socket.socket | None = None
        self.info: nn.ServerInfo | None = None
        self.version: nn.Version | None = None
        self.models: nn.ModelDefs | None = None
        self.stats = {
            "connects_sent": 0,
            "keepalives_sent": 0,
            "modeldef_requests": 0,
            "datagrams": 0,
            "server_infos": 0,
            "model_defs": 0,
            "other_messages": 0,
            "discarded_at_start": 0,
            "frames_before_server_info": 0,
        }
        self._want_models = True
        self._next_connect = 0.0
        self._next_keepalive = 0.0
        self._next_modeldef = 0.0
        self._last_frame: float | None = None
        self._silent = False
        self._started = 0.0
        self._next_nag = 0.0
        self._version_refused = False
        self._info_time = 0.0
        self._next_warn: dict[str, float] = {}

    @property
    def mode(self) -> str:
        return f"multicast {self.multicast}:{self.data_port}" if self.multicast else "unicast"

    def open(self) -> None:
        """Create and bind the sockets (OSError with the address on failure)."""
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            cmd.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            cmd.bind((self.local, 0))
        except OSError as e:
            cmd.close()
            raise OSError(
                e.errno, f"cannot bind the NatNet command socket on {self.local}: {e.strerror}"
            ) from None
        self.cmd = cmd
        if self.multicast:
            data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            try:
                data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                data.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                data.bind(("", self.data_port))
                data.setsockopt(
                    socket.IPPROTO_IP,
                    socket.IP_ADD_MEMBERSHIP,
                    socket.inet_aton(self.multicast) + socket.inet_aton(self.local),
                )
            except OSError as e:
                data.close()
                self.close()
                raise OSError(
                    e.errno,
                    f"cannot receive NatNet multicast {self.multicast}:{self.data_port} on "
                    f"interface {self.local}: {e.strerror}",
                ) from None
            self.data = data

    def close(self) -> None:
        for s in (self.cmd, self.data):
            if s is not None:
                s.close()
        self.cmd = self.data = None

    def _send(self, message_id: int, payload: bytes = b"") -> None:
        try:
            if message_id == nn.NAT_CONNECT:
                self.cmd.sendto(nn.encode_connect(), (self.server, self.command_port))
            else:
                self.cmd.sendto(
                    nn.encode_packet(message_id, payload), (self.server, self.command_port)
                )
        except OSError as e:  # e.g. no route yet: try again on the next tick
            self._warn("send", f"cannot send to {self.server}:{self.command_port}: {e.strerror}")

    def _warn(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now >= self._next_warn.get(kind, 0.0):
            self._next_warn[kind] = now + 5.0
            self.on_event(kind, text, "warn")

    def request_models(self) -> None:
        """Fetch the model definitions again (at most once per :data:`MODELDEF_RETRY`)."""
        self._want_models = True

    def _tick(self, now: float) -> None:
        connected = self.info is not None and not self._silent
        if not connected and now >= self._next_connect:
            self._send(nn.NAT_CONNECT)
            self.stats["connects_sent"] += 1
            self._next_connect = now + CONNECT_RETRY
        if self.info is None and now >= self._next_nag and now - self._started > 3.0:
            self.on_event(
                "no_server",
                f"no answer from the NatNet server at {self.server}:{self.command_port} "
                f"after {now - self._started:.0f} s: is Motive running with streaming on, "
                "and UDP 1510/1511 open in its firewall?",
                "warn",
            )
            self._next_nag = now + 10.0
        if self.info is not None and not self.multicast and now >= self._next_keepalive:
            self._send(nn.NAT_KEEPALIVE)
            self.stats["keepalives_sent"] += 1
            self._next_keepalive = now + KEEPALIVE
        if self.info is not None and self._want_models and now >= self._next_modeldef:
            self._send(nn.NAT_REQUEST_MODELDEF)
            self.stats["modeldef_requests"] += 1
            self._next_modeldef = now + MODELDEF_RETRY
        if self.info is not None and self._last_frame is None and now - self._info_time > SILENCE:
            self._warn(
                "no_frames",
                f"{self.info.app} answers but no frame arrived in {now - self._info_time:.0f} s "
                f"({self.mode}): is streaming enabled in Motive, with the same transmission "
                "type (multicast or unicast), group and ports as mocap.*?",
            )
        if (
            self.info is not None
            and self._last_frame is not None
            and now - self._last_frame > SILENCE
            and not self._silent
        ):
            self._silent = True
            self.on_event(
                "silence",
                f"no NatNet frame for {SILENCE:g} s from {self.server} ({self.mode}); "
                "connecting again",
                "warn",
            )

    def run(self, stop: threading.Event) -> None:
        """Receive until ``stop`` is set (the sockets must be :meth:`open`)."""
        socks = [s for s in (self.cmd, self.data) if s is not None]
        for s in socks:
            s.setblocking(False)
            # Frames multicast while the node was starting are stale; read as if fresh they would
            # also seed the clock offset with their queueing delay.  Start from an empty queue.
            while True:
                try:
                    s.recvfrom(_RECV)
                except OSError:
                    break
                self.stats["discarded_at_start"] += 1
        self._started = time.monotonic()
        while not stop.is_set():
            self._tick(time.monotonic())
            try:
                ready, _, _ = select.select(socks, [], [], 0.02)
            except (OSError, ValueError):  # closed under us: stopping
                return
            for s in ready:
                for _ in range(256):  # drain, but let the timers run now and then
                    try:
                        data, addr = s.recvfrom(_RECV)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError as e:  # e.g. ICMP port unreachable from a closed server port
                        self._warn("socket", f"receive error on the NatNet socket: {e.strerror}")
                        break
                    self._handle(data, addr, time.time())

    def _handle(self, data: bytes, addr, t_rx: float) -> None:
        self.stats["datagrams"] += 1
        if addr[0] != self.server:
            self.on_reject(
                "source",
                f"{len(data)}-byte datagram from {addr[0]}:{addr[1]}, not from the server "
                f"{self.server}",
            )
            return
        try:
            mid, payload = nn.split_packet(data)
            if mid == nn.NAT_FRAMEOFDATA:
                if self.version is None:
                    if (
                        self.info is not None
                    ):  # a version we do not parse: said once, counted every time
                        self.on_reject(
                            "version",
                            f"frame in NatNet {self.info.version[0]}.{self.info.version[1]}",
                        )
                    else:  # multicast frames flow before our connect is answered: not an error
                        self.stats["frames_before_server_info"] += 1
                    return
                frame = nn.parse_frame(payload, self.version)
                first = self._last_frame is None or self._silent
                self._last_frame = time.monotonic()
                if first:
                    self._silent = False
                    self.on_event(
                        "frames",
                        f"receiving NatNet frames from {self.server} ({self.mode})",
                        "info",
                    )
                self.on_frame(frame, t_rx)
            elif mid == nn.NAT_SERVERINFO:
                self._server_info(nn.parse_server_info(payload))
            elif mid == nn.NAT_MODELDEF:
                if self.version is None:
                    return
                self.models = nn.parse_model_defs(payload, self.version)
                self.stats["model_defs"] += 1
                self._want_models = False
                if self.on_models is not None:
                    self.on_models(self.models)
            else:
                self.stats["other_messages"] += 1
        except nn.NatNetError as e:
            self.on_reject(e.reason, e.detail)

    def _server_info(self, info: nn.ServerInfo) -> None:
        self.stats["server_infos"] += 1
        if self.info is None:
            self._info_time = time.monotonic()
        changed = self.info is None or info != self.info
        self.info = info
        try:
            nn.check_version(info.version)
        except nn.NatNetError as e:
            self.version = None
            if not self._version_refused:
                self.on_event("version", f"server {info.app}: {e.detail}", "error")
                self._version_refused = True
            return
        self.version = info.version
        if changed:
            v = ".".join(map(str, info.natnet_version))
            clock = (
                f"{info.clock_hz} Hz host clock"
                if info.clock_hz
                else "no host clock (software timestamps)"
            )
            self.on_event(
                "server",
                f"{info.app} {'.'.join(map(str, info.app_version))}, NatNet {v}, {clock}, "
                f"{self.mode}",
                "info",
            )
            self._want_models = True
            self._next_modeldef = 0.0


def body_targets(
    robots: list[RobotConfig],
) -> tuple[dict[int, str], dict[str, str], dict[str, str]]:
    """(streaming ID -> robot, rigid-body name -> robot, robot -> body label) from
    ``robots.mocap_body``.

    Raises
    ------
    ConfigError
        Two robots name the same body.
    """
    by_id: dict[int, str] = {}
    by_name: dict[str, str] = {}
    label: dict[str, str] = {}
    for r in robots:
        body = r.mocap_body if r.mocap_body is not None else r.id
        table, key = (by_id, int(body)) if body.isdigit() else (by_name, body)
        if key in table:
            raise ConfigError(f"robots {table[key]!r} and {r.id!r} both track mocap body {body!r}")
        table[key] = r.id
        label[r.id] = f"rigid body {body}" if body.isdigit() else body
    return by_id, by_name, label


class NatNetSource:
    """Frames from a :class:`NatNetClient` to the robots' poses.

    Parameters
    ----------
    mocap : MocapConfig
        ``server``, ``local``, ``multicast`` (empty: unicast), ``command_port``, ``data_port``.
    robots : list of RobotConfig
        The robots to track (``mocap_body``).
    up : {"y", "z"}
        Motive's up axis.
    sink : PoseSink
        Where poses, skips and rejects go.
    log : EventLog
        For events.
    frames : FrameSink, optional
        With frames on: one PoseFrame per NatNet frame, with its capture time and number; a
        body the frame does not bring tracked and admitted is ``valid = false``.
    """

    def __init__(
        self, mocap: MocapConfig, robots: list[RobotConfig], up: UpAxis, sink, log, frames=None
    ):
        self.by_id, self.by_name, self.labels = body_targets(robots)
        self.up = up
        self.sink = sink
        self.log = log
        self.frames = frames
        self.key = f"natnet/{mocap.server}:{mocap.command_port}"
        self.client = NatNetClient(
            mocap.server,
            mocap.command_port,
            mocap.data_port,
            mocap.multicast or None,
            mocap.local,
            self._on_frame,
            self._on_reject,
            self._on_event,
            self._on_models,
        )
        self.clock: ServerClock | None = None
        self.time_mode: str | None = None
        self._by_stream: dict[int, str] = dict(self.by_id)  # streaming ID -> robot, names resolved
        self._unknown_ids: set[int] = set()

    def open(self) -> None:
        self.client.open()

    def close(self) -> None:
        self.client.close()

    def run(self, stop: threading.Event) -> None:
        self.client.run(stop)

    def _on_event(self, kind: str, text: str, level: str) -> None:
        self.log.log(kind, text, level=level)

    def _on_reject(self, reason: str, detail: str) -> None:
        self.sink.reject(self.key, reason, detail)

    def _on_models(self, defs: nn.ModelDefs) -> None:
        ids = defs.ids_by_name()
        self._by_stream = dict(self.by_id)
        for name, robot in self.by_name.items():
            if name in ids:
                self._by_stream[ids[name]] = robot
        self._unknown_ids.clear()
        found = {robot: i for i, robot in self._by_stream.items() if i in defs.bodies}
        missing = [r for r in self.labels if r not in found]
        known = ", ".join(f"{n!r}={i}" for i, n in sorted(defs.bodies.items())) or "none"
        text = (
            "; ".join(f"{r} = rigid body {i}" for r, i in sorted(found.items()))
            or "no robot's body"
        )
        self.log.log("models", f"Motive rigid bodies: {known}; tracking {text}")
        if missing and defs.complete:
            self.log.log(
                "models",
                "not among Motive's rigid bodies: "
                + ", ".join(f"{r} ({self.labels[r]})" for r in missing)
                + ": check robots.mocap_body",
                level="warn",
            )

    def _capture_time(self, f: nn.Frame, t_rx: float) -> float:
        hz = self.client.info.clock_hz if self.client.info is not None else None
        if hz and f.transmit and (f.mid_exposure or f.data_received):
            mode = "mid_exposure" if f.mid_exposure else "data_received"
            t_cap = (f.mid_exposure or f.data_received) / hz
            t_tx = f.transmit / hz
        else:
            mode, t_cap, t_tx = "software", f.timestamp, f.timestamp
        if mode != self.time_mode:
            if self.time_mode is not None:
                self.log.log(
                    "time", f"capture times now from {mode} (were {self.time_mode})", level="warn"
                )
            self.time_mode = mode
            self.clock = ServerClock()
        self.clock.update(t_tx, t_rx)
        return self.clock.to_unix(t_cap)

    def _on_frame(self, f: nn.Frame, t_rx: float) -> None:
        self.sink.frame(self.key)
        capture = self._capture_time(f, t_rx)
        if f.models_changed:
            self.client.request_models()
        for b in f.bodies:
            robot = self._by_stream.get(b.id)
            if robot is None:
                self.sink.unmatched()
                if self.by_name and b.id not in self._unknown_ids:
                    self._unknown_ids.add(b.id)
                    self.client.request_models()
                continue
            if not b.tracked:
                self.sink.untracked(self.key, robot)
                continue
            try:
                pose = floor_pose((b.x, b.y, b.z), (b.qx, b.qy, b.qz, b.qw), self.up)
            except Rejected as e:
                self.sink.reject(
                    self.key, e.reason, f"{self.labels[robot]}: {e.detail}", robot, packet=False
                )
                continue
            if self.sink.publish(self.key, robot, pose, capture) and self.frames is not None:
                self.frames.update(robot, pose, capture)
        if self.frames is not None and self.sink.in_window(capture):
            self.frames.emit(capture, f.frame)

    def stats(self) -> dict:
        c = self.client
        info = c.info
        return {
            "server": c.server,
            "mode": c.mode,
            "app": None if info is None else f"{info.app} {'.'.join(map(str, info.app_version))}",
            "natnet_version": None if info is None else ".".join(map(str, info.natnet_version)),
            "clock_hz": None if info is None else info.clock_hz,
            "time_mode": self.time_mode,
            "clock_offset_s": self.clock.offset
            if self.clock is not None and self.clock.ready
            else None,
            "clock_resets": 0 if self.clock is None else self.clock.resets,
            "rigid_bodies": None
            if c.models is None
            else {str(i): n for i, n in sorted(c.models.bodies.items())},
            **c.stats,
        }
