"""File I/O every folder writer shares: atomic writes, SHA-256, JSON with one NaN policy.

- :func:`write_atomic`: readers see the old file or the new one, never half of one: a
  temporary file in the same folder, ``fsync``, ``os.replace`` onto the name, ``fsync``
  of the folder (so the rename itself survives a power cut).
- :func:`sha256_bytes`, :func:`sha256_file`: hex digests.
- :func:`to_jsonable` / :func:`json_text` / :func:`write_json`: numpy values, tuples and
  paths become plain JSON; **NaN and ±inf become** ``null`` (strict JSON, readable by any
  parser; a missing figure is "no value", not a number). :func:`canonical_sha256` hashes
  a JSON document independent of key order and layout.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np


def write_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably (see the module docstring)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def to_jsonable(x):
    """Recursively convert ``x`` for ``json.dumps``; NaN and ±inf become ``None``."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def json_text(doc, *, indent: int | None = 2, sort_keys: bool = False) -> str:
    """``doc`` as strict JSON text (:func:`to_jsonable` first), with a final newline."""
    return json.dumps(to_jsonable(doc), indent=indent, sort_keys=sort_keys, allow_nan=False) + "\n"


def write_json(path: str | Path, doc, *, indent: int | None = 2, sort_keys: bool = False) -> Path:
    """:func:`json_text` written with :func:`write_atomic`."""
    return write_atomic(path, json_text(doc, indent=indent, sort_keys=sort_keys).encode())


def canonical_sha256(doc) -> str:
    """SHA-256 of ``doc``'s canonical JSON (sorted keys, no spaces).

    ``NaN`` is hashed as the token ``NaN``: documents read back from files written before
    the one NaN policy may hold it, and their recorded hashes were taken that way.
    """
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return sha256_bytes(text.encode())
