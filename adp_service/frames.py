"""Frame columns as numpy arrays, and the CommandFrame decoder a bridge or a replayer runs.

msgspec writes a list of floats as one msgpack array of float64 items (a 0xcb tag and 8
big-endian bytes each), so a frame's float columns are read and written here as structured
numpy arrays in one go (:func:`float_column`, :func:`packed_floats`) instead of a Python float
per body.  :class:`CommandFrameDecoder` decodes a
:class:`~adp_service.messages.CommandFrame` with exactly the verdicts of
``decode_as(CommandFrame, ...)`` and :func:`~adp_service.messages.check_frame` (reasons
``malformed``, ``invalid``, ``schema``, ``frame``), its per-body checks on arrays and the ids
checked only when they change: ``decode_as`` spends about 2 ms on a frame of 1000 robots (the
id pattern and the range of every float), this about 0.07 ms.

No I/O; used by the controller's frame path (:mod:`adp_service.fleet`), the bridge
(:mod:`robot_bridge.fleet`) and the frame replayer (:mod:`adp_service.replay`).
"""

from __future__ import annotations

import re
from typing import Annotated, Any, NamedTuple

import msgspec
import numpy as np

from .messages import (
    MAX_BODIES,
    SCHEMA_VERSION,
    CommandFrame,
    MessageRejected,
    Seq,
    Stamp,
    _Header,
)

__all__ = [
    "F8",
    "float_column",
    "flag_column",
    "bounded",
    "array_head",
    "packed_floats",
    "encode_pose_frame",
    "check_ids",
    "CheckedHeader",
    "CommandColumns",
    "ColumnsDecoder",
    "CommandFrameDecoder",
    "PoseFrameHead",
]

F8 = np.dtype([("tag", "u1"), ("value", ">f8")])  # one msgpack float64: 0xcb, big-endian
_float_list = msgspec.msgpack.Decoder(list[float])
_ids_decoder = msgspec.msgpack.Decoder(Annotated[list[str], msgspec.Meta(max_length=MAX_BODIES)])
_ID = re.compile(r"[A-Za-z0-9_-]{1,32}")


def _array_header(b: memoryview) -> tuple[int, int] | None:
    """(length, header bytes) of a msgpack array at the start of ``b``; None for another type."""
    t = b[0] if len(b) else 0
    if 0x90 <= t <= 0x9F:
        return t & 0x0F, 1
    if t == 0xDC and len(b) >= 3:
        return int.from_bytes(b[1:3], "big"), 3
    if t == 0xDD and len(b) >= 5:
        return int.from_bytes(b[1:5], "big"), 5
    return None


def _listed(decoder: msgspec.msgpack.Decoder, b: memoryview, name: str, dtype) -> np.ndarray:
    """Column ``name`` through msgspec's ``decoder`` (its verdict as a MessageRejected)."""
    try:
        return np.array(decoder.decode(b), dtype)
    except msgspec.ValidationError as e:
        raise MessageRejected("invalid", f"{e} ({name})") from None
    except msgspec.DecodeError as e:
        raise MessageRejected("malformed", f"{e} ({name})") from None


def float_column(raw: msgspec.Raw, name: str) -> np.ndarray:
    """A msgpack array of numbers as a float array: float64 items read in one go (as msgspec
    writes them), anything else through msgspec (ints taken as floats, the rest refused)."""
    b = memoryview(raw)
    h = _array_header(b)
    if h is not None and len(b) == h[1] + 9 * h[0]:
        n, at = h
        # the tags every 9th byte, compared as bytes (a strided numpy compare costs 3x this)
        if bytes(b)[at::9] == b"\xcb" * n:
            return np.frombuffer(b, F8, count=n, offset=at)["value"].astype(float)
    return _listed(_float_list, b, name, float)


_flag_list = msgspec.msgpack.Decoder(Annotated[list[bool], msgspec.Meta(max_length=MAX_BODIES)])


def flag_column(raw: msgspec.Raw, name: str) -> np.ndarray:
    """A msgpack array of booleans as a bool array, read in one go (one byte each: 0xc2 false,
    0xc3 true); anything else through msgspec (which refuses it: ``invalid``)."""
    b = memoryview(raw)
    h = _array_header(b)
    if h is not None and len(b) == h[1] + h[0] and h[0] <= MAX_BODIES:
        n, at = h
        if b[at:].tobytes() == b"\xc3" * n:  # every one true: the common frame
            return np.ones(n, bool)
        a = np.frombuffer(b, np.uint8, count=n, offset=at)
        if ((a == 0xC2) | (a == 0xC3)).all():
            return a == 0xC3
    return _listed(_flag_list, b, name, bool)


def bounded(a: np.ndarray, name: str, bound: float) -> np.ndarray:
    """``a`` when it has at most MAX_BODIES entries, each within ``±bound`` (NaN is not):
    otherwise ``invalid``, naming the first entry out of range as msgspec does."""
    if a.size > MAX_BODIES:
        raise MessageRejected("invalid", f"{name} has more than {MAX_BODIES} entries")
    if not a.size or np.abs(a).max() <= bound:  # NaN's maximum is NaN: not taken here
        return a
    inside = np.abs(a) <= bound
    if not inside.all():
        k = int(np.flatnonzero(~inside)[0])
        raise MessageRejected(
            "invalid", f"Expected `float` within ±{bound:g} - at `$[{name}][{k}]`"
        )
    return a


def array_head(n: int) -> bytes:
    """The msgpack header of an array of ``n`` items (fixarray or array 16), as msgspec has it."""
    return bytes([0x90 | n]) if n < 16 else b"\xdc" + n.to_bytes(2, "big")


def packed_floats(a: np.ndarray) -> msgspec.Raw:
    """``a`` as the msgpack array of float64 msgspec would write for ``a.tolist()``."""
    out = np.empty(a.size, F8)
    out["tag"] = 0xCB
    out["value"] = a
    return msgspec.Raw(array_head(a.size) + out.tobytes())


class PoseFrameHead(msgspec.Struct, array_like=True, tag_field="type", tag="pose_frame"):
    """A PoseFrame's header alone (the columns after it are skipped): for a reader that needs
    only the frame's number and capture time."""

    schema: int
    robot: str
    seq: int
    stamp: float
    frame: int
    capture_time: float


class _PoseOut(PoseFrameHead, tag="pose_frame"):
    """PoseFrame's layout with the float columns packed by numpy: the same bytes as
    ``encode(PoseFrame(...))``, a test holds them equal."""

    ids: list[str]
    x: msgspec.Raw
    y: msgspec.Raw
    theta: msgspec.Raw
    valid: list[bool]


_encoder = msgspec.msgpack.Encoder()


def encode_pose_frame(
    robot: str,
    seq: int,
    stamp: float,
    frame: int,
    capture_time: float,
    ids: list[str],
    x: np.ndarray,
    y: np.ndarray,
    theta: np.ndarray,
    valid: list[bool],
) -> bytes:
    """A PoseFrame's bytes from arrays (the frame replayer's; a motion-capture source's)."""
    px, py, pt = (packed_floats(np.asarray(c, float)) for c in (x, y, theta))
    return _encoder.encode(
        _PoseOut(SCHEMA_VERSION, robot, seq, stamp, frame, capture_time, ids, px, py, pt, valid)
    )


def check_ids(raw: bytes) -> list[str]:
    """An ids column decoded, every id checked against the robot id pattern (``invalid``)."""
    try:
        ids = _ids_decoder.decode(raw)
    except msgspec.ValidationError as e:
        raise MessageRejected("invalid", f"{e} (ids)") from None
    except msgspec.DecodeError as e:
        raise MessageRejected("malformed", f"{e} (ids)") from None
    for k, i in enumerate(ids):
        if not _ID.fullmatch(i):
            raise MessageRejected(
                "invalid", f"Expected `str` matching the robot id pattern - at `$[ids][{k}]`"
            )
    return ids


CheckedHeader = _Header
"""The header every message has, checked as :mod:`adp_service.messages` checks it: the base of
a frame's layout whose per-body columns are read raw (``msgspec.Raw``) and checked on arrays by
a :class:`ColumnsDecoder`."""


class _CmdIn(CheckedHeader, tag="cmd_frame"):
    """CommandFrame's layout with the per-body checks left to :class:`CommandFrameDecoder`."""

    pose_frame: Seq
    pose_time: Stamp
    ids: msgspec.Raw  # decoded only when the bytes differ from the last frame's
    w_left: msgspec.Raw
    w_right: msgspec.Raw
    v: msgspec.Raw
    w: msgspec.Raw
    stop: Annotated[list[bool], msgspec.Meta(max_length=MAX_BODIES)]
    owner: Annotated[str, msgspec.Meta(max_length=32)] = ""
    epoch: Annotated[int, msgspec.Meta(ge=0, le=2**62)] = 0


_cmd_decoder = msgspec.msgpack.Decoder(_CmdIn)


class CommandColumns(NamedTuple):
    """A decoded, checked CommandFrame: ``head`` the frame as decoded (its header fields,
    ``pose_frame``, ``pose_time``, ``stop``, ``owner``, ``epoch``; its other columns raw), the
    ids and the float columns as arrays."""

    head: Any
    ids: list[str]
    w_left: np.ndarray
    w_right: np.ndarray
    v: np.ndarray
    w: np.ndarray


class ColumnsDecoder:
    """The checks a columnar frame gets, on arrays: decode ``payload`` with ``decoder`` (a
    struct with the columns as msgspec.Raw), its ``floats`` columns within ``±bound``, its ids
    (pattern, duplicates; only when the bytes differ from the last frame's: the same list is then
    handed out), the schema, every column as long as the ids (``flags`` the one list of bools).
    In the order and with the reasons of ``decode_as`` and ``check_frame``."""

    def __init__(self, decoder: msgspec.msgpack.Decoder, floats: tuple[str, ...], bound, flags):
        self.decoder, self.floats, self.bound, self.flags = decoder, floats, bound, flags
        self._raw: bytes | None = None
        self._ids: list[str] = []

    def __call__(self, payload: bytes) -> tuple[Any, list[str], list[np.ndarray], Any]:
        """(the decoded struct, its ids, its float columns as arrays, its flags: a bool array
        when the struct holds them raw, else the list)."""
        try:
            f = self.decoder.decode(payload)
        except msgspec.ValidationError as e:
            raise MessageRejected("invalid", str(e)) from None
        except msgspec.DecodeError as e:
            raise MessageRejected("malformed", str(e)) from None
        flags = getattr(f, self.flags)
        if isinstance(flags, msgspec.Raw):  # checked here, where msgspec would have
            flags = flag_column(flags, self.flags)
        cols = [bounded(float_column(getattr(f, c), c), c, self.bound) for c in self.floats]
        raw = bytes(f.ids)
        fresh = raw != self._raw
        ids = check_ids(raw) if fresh else self._ids
        if f.schema != SCHEMA_VERSION:
            raise MessageRejected("schema", f"schema version {f.schema}, expected {SCHEMA_VERSION}")
        n = len(ids)
        lengths = [(c, a.size) for c, a in zip(self.floats, cols)]
        for c, k in lengths + [(self.flags, len(flags))]:
            if k != n:
                raise MessageRejected("frame", f"{c} has {k} entries for {n} ids")
        if fresh:
            if len(set(ids)) != n:
                raise MessageRejected("frame", "an id appears twice in the frame")
            self._raw, self._ids = raw, ids
        return f, ids, cols, flags


class CommandFrameDecoder:
    """Decode a CommandFrame payload with the verdicts of ``decode_as`` and ``check_frame``.

    :meth:`columns` gives the arrays (:class:`CommandColumns`), a call the
    :class:`~adp_service.messages.CommandFrame` itself.  The last frame's ids are kept: the
    same bytes are not decoded or checked again, and the same list object is handed out.
    """

    def __init__(self):
        self._check = ColumnsDecoder(_cmd_decoder, ("w_left", "w_right", "v", "w"), 1e3, "stop")

    def columns(self, payload: bytes) -> CommandColumns:
        """The frame's columns; raises :class:`MessageRejected` as ``decode_as`` +
        ``check_frame`` would."""
        f, ids, cols, _ = self._check(payload)
        return CommandColumns(f, ids, *cols)

    def __call__(self, payload: bytes) -> CommandFrame:
        """The frame as the message (``decode_as(CommandFrame, payload)``, checked)."""
        c = self.columns(payload)
        h = c.head
        lists = {k: getattr(c, k).tolist() for k in ("w_left", "w_right", "v", "w")}
        kept = {k: getattr(h, k) for k in ("robot", "seq", "stamp", "pose_frame", "pose_time")}
        return CommandFrame(
            schema=SCHEMA_VERSION,
            ids=c.ids,
            stop=h.stop,
            owner=h.owner,
            epoch=h.epoch,
            **kept,
            **lists,
        )
