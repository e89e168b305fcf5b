"""An impairing UDP relay for tests: loses, delays, duplicates and so reorders datagrams.

Put it between the bridge and the robot: the bridge's config names the
relay's port as the robot's link port, the robot listens on its own port,
and the relay forwards commands to the robot and replies back to the
bridge, impairing both directions independently::

    bridge --cmd--> [relay: listen port] --cmd--> robot (target port)
    bridge <--rep-- [relay]              <--rep-- robot

Every datagram is, independently and per direction: dropped with
probability ``loss``; otherwise forwarded once, plus once more with
probability ``duplicate``, each copy after its own delay drawn uniformly
from ``[0, jitter]`` seconds.  Delays longer than the gap between frames
reorder them.  The random draws come from ``random.Random(seed)``, so the
decisions (not the thread timing) repeat from run to run.

The relay knows the link frames (``docs/link-protocol.md``) only well
enough to read the sequence number at bytes 40-47 of a 112-byte command
or a 128-byte reply, without the key: :meth:`Relay.truth` says which
command frames had at least one reply delivered back to the bridge, which
is what the bridge can count as acknowledged.

Loopback only, one thread, stopped by :meth:`Relay.stop` or after
``max_run`` seconds whatever happens.
"""

from __future__ import annotations

import heapq
import itertools
import random
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass, field, fields

__all__ = ["Relay", "DirectionStats"]

COMMAND_SIZE = 112
REPLY_SIZE = 128
_SEQ = struct.Struct("!Q")


def _seq_of(data: bytes, size: int) -> int | None:
    return _SEQ.unpack_from(data, 40)[0] if len(data) == size else None


@dataclass
class DirectionStats:
    """Counts of one direction: datagrams received, dropped, duplicated, delivered (copies sent)."""

    received: int = 0
    dropped: int = 0
    duplicated: int = 0
    delivered: int = 0
    max_delay_ms: float = 0.0
    seqs: set = field(
        default_factory=set
    )  # sequence numbers received (commands) or delivered (replies)

    def as_dict(self) -> dict:
        """Every field but ``seqs`` (the delay rounded to 1 us), and ``loss``: dropped/received."""
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "seqs"}
        loss = self.dropped / self.received if self.received else 0.0
        return d | {"loss": loss, "max_delay_ms": round(self.max_delay_ms, 3)}


class Relay:
    """A seeded, impairing UDP relay on 127.0.0.1 between a bridge and one robot.

    Parameters
    ----------
    target : int
        The robot's UDP port on 127.0.0.1.
    loss : float
        Probability that a datagram is dropped, each direction.
    jitter : float
        Largest extra delay of a forwarded copy, s (uniform on [0, jitter]).
    duplicate : float
        Probability that a forwarded datagram is sent twice (independent delays).
    seed : int
        Seed of the random decisions.
    max_run : float
        The relay thread ends after this many seconds even without :meth:`stop`.
    port : int
        Port to listen on for the bridge (0: any free port; read :attr:`port`).
    """

    def __init__(
        self,
        target: int,
        loss: float = 0.2,
        jitter: float = 0.05,
        duplicate: float = 0.1,
        seed: int = 0,
        max_run: float = 120.0,
        port: int = 0,
    ):
        self.target = ("127.0.0.1", int(target))
        self.loss, self.jitter, self.duplicate = float(loss), float(jitter), float(duplicate)
        self.seed = seed
        self.max_run = float(max_run)
        self.rng = random.Random(seed)
        self.down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the bridge
        self.down.bind(("127.0.0.1", port))
        self.port = self.down.getsockname()[1]
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the robot
        self.up.bind(("127.0.0.1", 0))
        self.up.connect(self.target)
        for s in (self.down, self.up):
            s.setblocking(False)
        self.commands = DirectionStats()
        self.replies = DirectionStats()
        self.bridge_addr: tuple | None = None
        self._queue: list = []  # (due monotonic s, n, socket, data, addr)
        self._n = itertools.count()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="udp-relay", daemon=True)

    def start(self) -> Relay:
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close both sockets (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        for s in (self.down, self.up):
            s.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # the relay thread -------------------------------------------------------

    def _impair(
        self, stats: DirectionStats, sock: socket.socket, data: bytes, addr, now: float
    ) -> int:
        """Decide the fate of one datagram; returns the number of copies scheduled."""
        stats.received += 1
        if self.rng.random() < self.loss:
            stats.dropped += 1
            return 0
        copies = 2 if self.rng.random() < self.duplicate else 1
        stats.duplicated += copies - 1
        for _ in range(copies):
            delay = self.rng.uniform(0.0, self.jitter)
            stats.max_delay_ms = max(stats.max_delay_ms, delay * 1e3)
            heapq.heappush(self._queue, (now + delay, next(self._n), sock, data, addr))
        return copies

    def _run(self) -> None:
        end = time.monotonic() + self.max_run
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= end:
                return
            while self._queue and self._queue[0][0] <= now:
                _, _, sock, data, addr = heapq.heappop(self._queue)
                try:
                    if addr is None:
                        sock.send(data)
                    else:
                        sock.sendto(data, addr)
                except OSError:
                    continue  # the far end is gone: as lost as a dropped frame
                with self._lock:
                    if sock is self.up:
                        self.commands.delivered += 1
                    else:
                        self.replies.delivered += 1
                        seq = _seq_of(data, REPLY_SIZE)
                        if seq is not None:
                            self.replies.seqs.add(seq)
            timeout = min(0.05, end - now)
            if self._queue:
                timeout = max(0.0, min(timeout, self._queue[0][0] - time.monotonic()))
            ready = select.select([self.down, self.up], [], [], timeout)[0]
            now = time.monotonic()
            for sock in ready:
                while True:
                    try:
                        data, addr = sock.recvfrom(4096)
                    except (BlockingIOError, ConnectionRefusedError):
                        break
                    except OSError:
                        return
                    with self._lock:
                        if sock is self.down:
                            self.bridge_addr = addr
                            seq = _seq_of(data, COMMAND_SIZE)
                            if seq is not None:
                                self.commands.seqs.add(seq)
                            self._impair(self.commands, self.up, data, None, now)
                        elif self.bridge_addr is not None:
                            self._impair(self.replies, self.down, data, self.bridge_addr, now)

    # what happened ----------------------------------------------------------

    def truth(self) -> dict:
        """What the relay did, and the loss the bridge should see.

        ``expected_loss``: the fraction of command frames (distinct sequence
        numbers from the bridge) for which no reply was delivered back to the
        bridge, whether the command, every reply, or the robot's acceptance
        was missing.  ``independent_loss``: what ``loss`` alone predicts
        when both directions drop independently, ``1 - (1 - loss)^2``.
        """
        with self._lock:
            sent = len(self.commands.seqs)
            answered = len(self.commands.seqs & self.replies.seqs)
            return {
                "seed": self.seed,
                "loss_setting": self.loss,
                "jitter_s": self.jitter,
                "duplicate": self.duplicate,
                "commands": self.commands.as_dict(),
                "replies": self.replies.as_dict(),
                "command_frames": sent,
                "answered_frames": answered,
                "expected_loss": 1.0 - answered / sent if sent else 0.0,
                "independent_loss": 1.0 - (1.0 - self.loss) ** 2,
            }
