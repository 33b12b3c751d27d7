"""Model folders: ``model.safetensors`` (weights) + ``model.json`` (everything else). No pickle.

``model.json`` holds the architecture (``kind: "chain"`` for a
:class:`~kinlearn.model.chain.net.ChainNet`, else the paper's cells), the normalisation, the
robot identity (name, control names, limits hash), the training range per control
(``training_range: {lower, upper}``), the dataset checksum, the training
settings, the metrics, the software version and ``weights_sha256`` (of the
weights file). The weights file's safetensors header in turn stores the SHA-256
of ``model.json``'s canonical content (all of it but ``weights_sha256``), so an
edit to either file is detected. :func:`load_model` checks all of it and raises
:class:`~kinlearn.errors.ModelError` naming the file and field.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from kinlearn import __version__
from kinlearn.errors import InputError, ModelError
from kinlearn.hal.description import check_identity
from kinlearn.model.cells.evaluator import LearnedPoseModel
from kinlearn.model.cells.net import AugNetSpec
from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.chain.net import ChainSpec

log = logging.getLogger(__name__)

FORMAT = "kinlearn-model"
FORMAT_VERSION = 1
WEIGHTS = "model.safetensors"
METADATA = "model.json"
_META_HASH_KEY = "kinlearn_model_json_sha256"
_NORMALIZATION = ("input_offset", "input_scale", "position_offset", "position_scale")
_REQUIRED = (
    "format",
    "format_version",
    "software_version",
    "architecture",
    "normalization",
    "robot_identity",
    "training_range",
    "dataset_checksum",
    "settings",
    "metrics",
    "tensors",
    "meta",
    "weights_sha256",
)


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, Path):
        return str(value)
    return value


def _canonical_hash(doc: dict) -> str:
    body = {k: v for k, v in doc.items() if k != "weights_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _tensor_name(group: str, kind: str, layer: int) -> str:
    return f"{group}.{kind}{layer}"


def _expected_shapes(spec: AugNetSpec) -> dict[str, list[int]]:
    shapes = {}
    for names, hidden, out in spec.groups():
        key = "+".join(names)
        sizes = (spec.encoded_dim, *hidden, out)
        for layer, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            shapes[_tensor_name(key, "W", layer)] = [len(names), fan_out, fan_in]
            shapes[_tensor_name(key, "b", layer)] = [len(names), fan_out]
    return shapes


def save_model(folder: str | Path, model: LearnedPoseModel | ChainPoseModel, *, meta: dict) -> Path:
    """Write ``model`` and ``meta`` (method, settings, metrics, dataset checksum…) to ``folder``."""
    from safetensors.numpy import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    spec_d = model.spec.to_dict()
    tensors = {}
    if isinstance(model, ChainPoseModel):
        tensors = {k: np.ascontiguousarray(v) for k, v in model.tensors.items()}
    else:
        for key, layers in model.layers.items():
            for layer, (w, b) in enumerate(layers):
                tensors[_tensor_name(key, "W", layer)] = np.ascontiguousarray(w)
                tensors[_tensor_name(key, "b", layer)] = np.ascontiguousarray(b)
    lo, hi = model.training_range
    meta = _jsonable(dict(meta))
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software_version": __version__,
        "architecture": {k: v for k, v in spec_d.items() if k not in _NORMALIZATION},
        "normalization": {k: spec_d[k] for k in _NORMALIZATION},
        "robot_identity": _jsonable(model.robot_identity),
        "training_range": {"lower": lo.tolist(), "upper": hi.tolist()},
        "dataset_checksum": meta.get("dataset_checksum", ""),
        "settings": meta.get("settings", {}),
        "metrics": meta.get("metrics", {}),
        "tensors": {name: list(t.shape) for name, t in sorted(tensors.items())},
        "meta": meta,
    }
    weights = folder / WEIGHTS
    tmp_w = folder / (WEIGHTS + ".tmp")
    save_file(tensors, str(tmp_w), metadata={_META_HASH_KEY: _canonical_hash(doc)})
    doc["weights_sha256"] = _file_sha256(tmp_w)
    tmp_j = folder / (METADATA + ".tmp")
    tmp_j.write_text(json.dumps(doc, indent=1, allow_nan=True) + "\n")
    os.replace(tmp_w, weights)
    os.replace(tmp_j, folder / METADATA)
    log.info("saved model to %s", folder)
    return folder


def read_model_json(folder: str | Path) -> dict:
    """``model.json`` parsed and checked for its required keys (weights not checked)."""
    path = Path(folder) / METADATA
    if not Path(folder).is_dir():
        raise ModelError("model folder not found", file=folder)
    if not path.is_file():
        raise ModelError("missing", file=path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelError(f"not valid JSON ({err})", file=path) from None
    if not isinstance(doc, dict):
        raise ModelError("not a JSON object", file=path)
    for key in _REQUIRED:
        if key not in doc:
            raise ModelError("missing", file=path, field=key)
    if doc["format"] != FORMAT or doc["format_version"] != FORMAT_VERSION:
        raise ModelError(
            f"unsupported format {doc['format']!r} v{doc['format_version']!r}",
            file=path,
            field="format",
        )
    return doc


def load_model(
    folder: str | Path, *, robot_identity: dict | None = None
) -> LearnedPoseModel | ChainPoseModel:
    """Load and verify a model folder; ``robot_identity`` (if given) must match the model's."""
    from safetensors import SafetensorError, safe_open

    folder = Path(folder)
    doc = read_model_json(folder)
    jpath = folder / METADATA
    wpath = folder / WEIGHTS
    if not wpath.is_file():
        raise ModelError("missing", file=wpath)
    if _file_sha256(wpath) != doc["weights_sha256"]:
        raise ModelError(
            "weights file does not match its recorded SHA-256 (corrupted or replaced)",
            file=wpath,
        )
    try:
        with safe_open(str(wpath), framework="numpy") as f:
            header = f.metadata() or {}
            arrays = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError) as err:
        raise ModelError(f"cannot read weights ({err})", file=wpath) from None
    if header.get(_META_HASH_KEY) != _canonical_hash(doc):
        raise ModelError(
            "metadata was edited after saving (hash differs from the weights file's record)",
            file=jpath,
        )
    arch = doc["architecture"]
    chain = isinstance(arch, dict) and arch.get("kind") == "chain"
    try:
        kind = ChainSpec if chain else AugNetSpec
        spec = kind.from_dict({**arch, **doc["normalization"]})
    except (TypeError, ValueError) as err:
        raise ModelError(f"bad architecture ({err})", file=jpath, field="architecture") from None
    expected = spec.tensor_shapes() if chain else _expected_shapes(spec)
    got = {name: list(a.shape) for name, a in arrays.items()}
    if got != expected or doc["tensors"] != expected:
        raise ModelError("weights do not fit the architecture", file=wpath, field="tensors")
    for name, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ModelError("non-finite weights", file=wpath, field=name)
    identity = doc["robot_identity"]
    if not isinstance(identity, dict) or not {"name", "controls", "limits_hash"} <= set(identity):
        raise ModelError("incomplete robot identity", file=jpath, field="robot_identity")
    if robot_identity is not None:
        try:
            check_identity(robot_identity, identity, what="the robot", against="the model")
        except InputError as err:
            raise ModelError(err.message, file=jpath, field=err.field) from None
    tr = doc["training_range"]
    try:
        lo = np.asarray(tr["lower"], dtype=np.float64)
        hi = np.asarray(tr["upper"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise ModelError("needs lower and upper", file=jpath, field="training_range") from None
    if lo.shape != (spec.n_inputs,) or hi.shape != (spec.n_inputs,) or np.any(lo > hi):
        raise ModelError("bad shape or order", file=jpath, field="training_range")
    if doc["software_version"] != __version__:
        log.warning("model %s was saved by kinlearn %s", folder, doc["software_version"])
    if chain:
        return ChainPoseModel(
            spec, arrays, robot_identity=identity, training_range=(lo, hi), meta=doc["meta"]
        )
    layers = {}
    for names, hidden, _ in spec.groups():
        key = "+".join(names)
        layers[key] = [
            (arrays[_tensor_name(key, "W", i)], arrays[_tensor_name(key, "b", i)])
            for i in range(len(hidden) + 1)
        ]
    return LearnedPoseModel(
        spec, layers, robot_identity=identity, training_range=(lo, hi), meta=doc["meta"]
    )
