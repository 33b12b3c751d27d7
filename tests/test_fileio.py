"""kinlearn.fileio: atomic writes, hashing, one NaN policy for JSON."""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from kinlearn.fileio import (
    canonical_sha256,
    json_text,
    sha256_bytes,
    sha256_file,
    to_jsonable,
    write_atomic,
    write_json,
)


def test_write_atomic_replaces_and_leaves_no_temporary(tmp_path):
    f = tmp_path / "a.bin"
    f.write_bytes(b"old")
    write_atomic(f, b"new content")
    assert f.read_bytes() == b"new content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_write_atomic_failure_keeps_the_old_file(tmp_path, monkeypatch):
    f = tmp_path / "a.bin"
    f.write_bytes(b"old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        write_atomic(f, b"new")
    assert f.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]  # temporary removed


def test_hashes(tmp_path):
    data = os.urandom(3 << 20)  # more than one read block
    f = tmp_path / "x"
    f.write_bytes(data)
    assert sha256_file(f) == sha256_bytes(data) == hashlib.sha256(data).hexdigest()


def test_one_nan_policy_strict_json():
    doc = {
        "a": np.float32(1.5),
        "b": [np.nan, np.inf, -np.inf, 2.0],
        "c": np.arange(3),
        "d": (1, 2),
        "e": Path("/x"),
        "f": np.bool_(True),
        4: "int key",
    }
    text = json_text(doc)

    def refuse(token):
        raise AssertionError(f"non-strict JSON token {token}")

    back = json.loads(text, parse_constant=refuse)
    assert back == {
        "a": 1.5,
        "b": [None, None, None, 2.0],
        "c": [0, 1, 2],
        "d": [1, 2],
        "e": "/x",
        "f": True,
        "4": "int key",
    }
    assert to_jsonable(float("nan")) is None and to_jsonable(math.inf) is None


def test_write_json_and_canonical_hash(tmp_path):
    f = write_json(tmp_path / "m.json", {"z": 1, "a": [1.0, float("nan")]}, sort_keys=True)
    assert f.read_text() == '{\n  "a": [\n    1.0,\n    null\n  ],\n  "z": 1\n}\n'
    assert canonical_sha256({"a": 1, "b": [2, 3]}) == canonical_sha256({"b": [2, 3], "a": 1})
    assert canonical_sha256({"a": 1}) != canonical_sha256({"a": 2})
