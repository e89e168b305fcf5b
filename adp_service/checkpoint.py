"""Critic-weight checkpoints: written atomically, refused when corrupt or foreign.

A checkpoint is ``{dir}/checkpoint-{robot}.json``::

    {"format": "adp-service-checkpoint", "schema": 1, "robot": "qbot1",
     "law": "adp_fxt", "n_weights": 6, "gains": "<sha256 of the law's gains>",
     "W": [...], "t": 12.3, "saved_at": 1765000000.0}

:func:`save` writes a temporary file, fsyncs it, renames it over the old
one and fsyncs the folder, so a crash at any instant leaves either the old
or the new checkpoint whole.  :func:`load` returns the weights only if the
file is ours, for this robot, this law and these gains, with finite weights
of the right length; otherwise it raises :class:`CheckpointRefused` saying why.

A fleet (the controller on pose frames) writes one file for all its robots instead,
``{dir}/fleet-checkpoint.json`` (:func:`save_fleet`, as atomically)::

    {"format": "adp-service-checkpoint", "schema": 1, "kind": "fleet", "law": "adp_fxt",
     "n_weights": 6, "gains": "...", "saved_at": 1765000000.0,
     "robots": ["qbot1", ...], "t": [12.3, ...], "W": [...]}

(``W`` robot by robot, ``n_weights`` each.)

:func:`load` reads both: a robot's entry in the fleet file and its own file, the newer one
(``saved_at``) when both are valid; a refused own file is superseded by a valid fleet entry.
The fleet file is parsed once per version on disk (1000 robots resume from one read).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import msgspec

__all__ = [
    "CheckpointRefused",
    "path_for",
    "fleet_path",
    "gains_fingerprint",
    "save",
    "save_fleet",
    "load",
]

FORMAT = "adp-service-checkpoint"
SCHEMA = 1
FLEET_NAME = "fleet-checkpoint.json"


class CheckpointRefused(ValueError):
    """A checkpoint that must not be used; the message says why."""


def path_for(folder: str | Path, robot: str) -> Path:
    return Path(folder) / f"checkpoint-{robot}.json"


def fleet_path(folder: str | Path) -> Path:
    """The fleet's one checkpoint file (no robot's file can have this name)."""
    return Path(folder) / FLEET_NAME


def gains_fingerprint(gains) -> str:
    """A short hash of a gains Struct (weights learned under other gains are foreign)."""
    blob = json.dumps(msgspec.to_builtins(gains), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def save(folder: str | Path, robot: str, law: str, gains, W, t: float, saved_at: float) -> Path:
    """Write the checkpoint of ``robot`` atomically (write, fsync, rename, fsync folder)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = path_for(folder, robot)
    doc = {
        "format": FORMAT,
        "schema": SCHEMA,
        "robot": robot,
        "law": law,
        "n_weights": len(W),
        "gains": gains_fingerprint(gains),
        "W": [float(w) for w in W],
        "t": float(t),
        "saved_at": float(saved_at),
    }
    _write_atomic(path, json.dumps(doc).encode())
    return path


def _write_atomic(path: Path, blob: bytes) -> None:
    """``blob`` to ``path``: a temporary file written and fsynced, renamed over the old one, the
    folder fsynced (a crash leaves the old file or the new one, whole)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(blob)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_fleet(
    folder: str | Path,
    robots: Sequence[str],
    law: str,
    gains,
    n_weights: int,
    W: Sequence[float],
    t: Sequence[float],
    saved_at: float,
) -> Path:
    """Write every robot's weights and trajectory time in one file, atomically: one write and
    two fsyncs for the whole fleet.  ``W``: the weights robot by robot, ``n_weights`` each
    (``W[k * n_weights:(k + 1) * n_weights]`` for ``robots[k]``), ``t[k]`` its time.  Flat
    lists: no container per robot for the garbage collector to walk (a gen-0 collection over
    a dict and a list per robot stalled the frame path ~1 ms every interval)."""
    if len(W) != n_weights * len(robots) or len(t) != len(robots):
        raise ValueError(f"{len(W)} weights and {len(t)} times for {len(robots)} robots")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = fleet_path(folder)
    doc = {
        "format": FORMAT,
        "schema": SCHEMA,
        "kind": "fleet",
        "law": law,
        "n_weights": n_weights,
        "gains": gains_fingerprint(gains),
        "saved_at": float(saved_at),
        "robots": list(robots),
        "t": [float(x) for x in t],
        "W": [float(w) for w in W],
    }
    _write_atomic(path, msgspec.json.encode(doc))
    return path


def load(
    folder: str | Path, robot: str, law: str, gains, n_weights: int
) -> tuple[list[float], dict] | None:
    """The saved weights of ``robot`` and the checkpoint's fields, or None when there is no
    checkpoint: its own file's or its entry in the fleet file (``doc["file"]`` names the fleet
    file), the newer of the two valid ones.

    Raises
    ------
    CheckpointRefused
        As :func:`load_own` says, unless the fleet file has a valid entry for the robot; or the
        fleet file's reason when it is refused and the robot has no file of its own.
    """
    try:
        shared = _fleet_entry(Path(folder), robot, law, gains, n_weights)
    except CheckpointRefused:
        if not path_for(folder, robot).exists():
            raise
        shared = None  # the robot's own file decides
    try:
        own = load_own(folder, robot, law, gains, n_weights)
    except CheckpointRefused:
        if shared is None:
            raise
        return shared
    if own is None or (shared is not None and shared[1]["saved_at"] >= _saved_at(own[1])):
        return shared if shared is not None else own
    return own


def _saved_at(doc: dict) -> float:
    t = doc.get("saved_at")
    return float(t) if isinstance(t, (int, float)) else -math.inf


_fleet_cache: dict[Path, tuple[tuple | None, dict | CheckpointRefused]] = {}


def _read_fleet(path: Path) -> dict | None:
    """The fleet file parsed and its header checked (format, schema, kind), once per version
    on disk; None when there is none."""
    try:
        st = path.stat()
        key: tuple | None = (st.st_ino, st.st_mtime_ns, st.st_size)
    except OSError:
        key = None  # _read says why
    hit = _fleet_cache.get(path)
    if key is None or hit is None or hit[0] != key:
        got: dict | CheckpointRefused | None
        try:
            text = _read(path)
            got = None if text is None else _parse_fleet(path, text)
        except CheckpointRefused as e:
            got = e
        _fleet_cache.clear()  # one fleet file in use at a time
        if got is None:
            return None
        _fleet_cache[path] = hit = (key, got)
    if isinstance(hit[1], CheckpointRefused):
        raise hit[1]
    return hit[1]


def _read(path: Path) -> bytes | None:
    """The file's bytes; None when there is none; refused when it cannot be read."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise CheckpointRefused(f"{path}: cannot read: {e.strerror}") from None


def _parse_fleet(path: Path, text: bytes) -> dict:
    try:
        doc = json.loads(text)
    except ValueError:
        raise CheckpointRefused(f"{path}: corrupt (not JSON)") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("kind") != "fleet":
        raise CheckpointRefused(f"{path}: not an adp-service fleet checkpoint")
    if doc.get("schema") != SCHEMA:
        raise CheckpointRefused(f"{path}: schema {doc.get('schema')!r}, expected {SCHEMA}")
    robots, t, W, nw = (doc.get(k) for k in ("robots", "t", "W", "n_weights"))
    if not (
        isinstance(robots, list)
        and isinstance(t, list)
        and isinstance(W, list)
        and isinstance(nw, int)
        and isinstance(doc.get("saved_at"), float)
        and len(t) == len(robots)
        and len(W) == nw * len(robots)
    ):
        raise CheckpointRefused(f"{path}: corrupt (robots, t, W, n_weights or saved_at)")
    doc["_index"] = {r: k for k, r in enumerate(robots) if isinstance(r, str)}
    return doc


def _fleet_entry(
    folder: Path, robot: str, law: str, gains, n_weights: int
) -> tuple[list[float], dict] | None:
    """``robot``'s weights and fields from the fleet file; None when it has no entry."""
    path = fleet_path(folder)
    doc = _read_fleet(path)
    if doc is None:
        return None
    for field, want in (("law", law), ("gains", gains_fingerprint(gains))):
        if doc.get(field) != want:
            raise CheckpointRefused(
                f"{path}: foreign checkpoint ({field} {doc.get(field)!r}, expected {want!r})"
            )
    k = doc["_index"].get(robot)
    if k is None:
        return None
    nw = doc["n_weights"]
    if nw != n_weights:
        raise CheckpointRefused(f"{path}: {nw} weights, expected {n_weights}")
    W, t = doc["W"][k * nw : (k + 1) * nw], doc["t"][k]
    _check_weights(path, W, n_weights, f" for {robot}")
    if not isinstance(t, (int, float)) or not math.isfinite(t):
        raise CheckpointRefused(f"{path}: no trajectory time for {robot}")
    fields = {k: doc[k] for k in ("format", "schema", "law", "n_weights", "gains", "saved_at")}
    return [float(w) for w in W], {**fields, "robot": robot, "t": float(t), "file": str(path)}


def _check_weights(path: Path, W, n_weights: int, whose: str = "") -> None:
    if not isinstance(W, list) or len(W) != n_weights:
        raise CheckpointRefused(
            f"{path}: {len(W) if isinstance(W, list) else 'no'} weights{whose}, "
            f"expected {n_weights}"
        )
    if not all(isinstance(w, (int, float)) and math.isfinite(w) and abs(w) < 1e6 for w in W):
        raise CheckpointRefused(f"{path}: non-finite or absurd weights{whose}")


def load_own(
    folder: str | Path, robot: str, law: str, gains, n_weights: int
) -> tuple[list[float], dict] | None:
    """The saved weights of ``robot`` in its own file, or None when there is none.

    Raises
    ------
    CheckpointRefused
        Unreadable, not ours, another schema, robot, law or gains, wrong
        length or non-finite weights.
    """
    path = path_for(folder, robot)
    text = _read(path)
    if text is None:
        return None
    try:
        doc = json.loads(text)
    except ValueError:
        raise CheckpointRefused(f"{path}: corrupt (not JSON)") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointRefused(f"{path}: not an adp-service checkpoint")
    if doc.get("schema") != SCHEMA:
        raise CheckpointRefused(f"{path}: schema {doc.get('schema')!r}, expected {SCHEMA}")
    for field, want in (("robot", robot), ("law", law), ("gains", gains_fingerprint(gains))):
        if doc.get(field) != want:
            raise CheckpointRefused(
                f"{path}: foreign checkpoint ({field} {doc.get(field)!r}, expected {want!r})"
            )
    W = doc.get("W")
    _check_weights(path, W, n_weights)
    return [float(w) for w in W], doc
