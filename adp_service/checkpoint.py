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
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import msgspec

__all__ = ["CheckpointRefused", "path_for", "gains_fingerprint", "save", "load"]

FORMAT = "adp-service-checkpoint"
SCHEMA = 1


class CheckpointRefused(ValueError):
    """A checkpoint that must not be used; the message says why."""


def path_for(folder: str | Path, robot: str) -> Path:
    return Path(folder) / f"checkpoint-{robot}.json"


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
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(doc, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    return path


def load(
    folder: str | Path, robot: str, law: str, gains, n_weights: int
) -> tuple[list[float], dict] | None:
    """The saved weights of ``robot``, or None when there is no checkpoint.

    Raises
    ------
    CheckpointRefused
        Unreadable, not ours, another schema, robot, law or gains, wrong
        length or non-finite weights.
    """
    path = path_for(folder, robot)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise CheckpointRefused(f"{path}: cannot read: {e.strerror}") from None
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
    if not isinstance(W, list) or len(W) != n_weights:
        raise CheckpointRefused(
            f"{path}: {len(W) if isinstance(W, list) else 'no'} weights, expected {n_weights}"
        )
    if not all(isinstance(w, (int, float)) and math.isfinite(w) and abs(w) < 1e6 for w in W):
        raise CheckpointRefused(f"{path}: non-finite or absurd weights")
    return [float(w) for w in W], doc
