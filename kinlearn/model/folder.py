"""Model folders: ``model.safetensors`` (weights) + ``model.json`` (everything else). No pickle.

``model.json`` holds the architecture (with ``kind`` naming the model kind,
:mod:`kinlearn.model.kinds`; the cells' architecture names none), the normalisation, the
robot identity (name, control names, limits hash), the training range per control
(``training_range: {lower, upper}``), the dataset checksum, the training settings, the
metrics, the software version and ``weights_sha256`` (of the weights file). The weights
file's safetensors header in turn stores the SHA-256 of ``model.json``'s canonical
content (all of it but ``weights_sha256``), so an edit to either file is detected. Both
files are written atomically (:func:`kinlearn.fileio.write_atomic`: fsync, rename,
fsync of the folder), the weights first. :func:`load_model` checks all of it and raises
:class:`~kinlearn.errors.ModelError` naming the file and field.

Every kind is saved and loaded the same way, through its registry entry: the spec's
``to_dict``/``from_dict`` and ``tensor_shapes()``, the evaluator's ``weights()`` and
``from_weights``. Nothing here imports torch.

Format 2 adds ensembles (:class:`~kinlearn.model.ensemble.EnsemblePoseModel`): one folder,
the members' tensors under ``member<k>.<name>`` (one shared architecture and
normalisation), and ``ensemble: {members, calibration, …}`` in model.json (the
uncertainty calibration: the distribution assumed and, per output, the fitted scale and
floor), and ``point`` (``"anchor"``: member 0 is the point prediction, the others give the
spread; optional, its absence meaning ``"mean"``, the ensembles saved before it). A
format-1 folder (one model, no ``ensemble``) still loads.

Format 3 adds ``form_selection``: how ``kinlearn fit`` chose the model's form from the data
(:mod:`kinlearn.train.form_selection`: each candidate tried, its validation errors and
score, the winner and why, the seconds it took), or why it did not (a form given by the
robot's ``model_hints`` or ``--set``); and the ``pcc`` kind (:mod:`kinlearn.model.pcc`).
Format-1 and -2 folders (no ``form_selection``) still load.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from kinlearn import __version__
from kinlearn.errors import InputError, ModelError
from kinlearn.fileio import (
    canonical_sha256,
    json_text,
    sha256_bytes,
    sha256_file,
    to_jsonable,
    write_atomic,
)
from kinlearn.hal.description import check_identity
from kinlearn.model import kinds
from kinlearn.model.ensemble import POINTS, EnsemblePoseModel, member_prefix
from kinlearn.model.trained import TrainedPoseModel

log = logging.getLogger(__name__)

FORMAT = "kinlearn-model"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
WEIGHTS = "model.safetensors"
METADATA = "model.json"
_META_HASH_KEY = "kinlearn_model_json_sha256"
#: spec fields model.json keeps under "normalization" (those a kind's spec has)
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


def _canonical_hash(doc: dict) -> str:
    return canonical_sha256({k: v for k, v in doc.items() if k != "weights_sha256"})


def save_model(folder: str | Path, model: TrainedPoseModel, *, meta: dict) -> Path:
    """Write ``model`` and ``meta`` (method, settings, metrics, dataset checksum…) to ``folder``."""
    from safetensors.numpy import save

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ensemble = isinstance(model, EnsemblePoseModel)
    kinds.kind_of(model.members[0] if ensemble else model)  # a registered kind, or TypeError
    spec_d = model.spec.to_dict()
    tensors = {k: np.ascontiguousarray(v) for k, v in model.weights().items()}
    lo, hi = model.training_range
    meta = to_jsonable(dict(meta))
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software_version": __version__,
        "architecture": {k: v for k, v in spec_d.items() if k not in _NORMALIZATION},
        "normalization": {k: spec_d[k] for k in _NORMALIZATION if k in spec_d},
        "robot_identity": to_jsonable(model.robot_identity),
        "training_range": {"lower": lo.tolist(), "upper": hi.tolist()},
        "dataset_checksum": meta.get("dataset_checksum", ""),
        "settings": meta.get("settings", {}),
        "metrics": meta.get("metrics", {}),
        "tensors": {name: list(t.shape) for name, t in sorted(tensors.items())},
        "meta": meta,
    }
    if "form_selection" in meta:
        doc["form_selection"] = meta["form_selection"]
    if ensemble:
        doc["ensemble"] = {
            "members": model.size,
            "point": model.point,
            "calibration": model.calibration,
            "member_meta": meta.get("ensemble_members", []),
        }
    doc = to_jsonable(doc)
    weights = save(tensors, metadata={_META_HASH_KEY: _canonical_hash(doc)})
    doc["weights_sha256"] = sha256_bytes(weights)
    write_atomic(folder / WEIGHTS, weights)
    write_atomic(folder / METADATA, json_text(doc, indent=1).encode())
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
    if doc["format"] != FORMAT or doc["format_version"] not in READABLE_VERSIONS:
        raise ModelError(
            f"unsupported format {doc['format']!r} v{doc['format_version']!r}",
            file=path,
            field="format",
        )
    return doc


def load_model(folder: str | Path, *, robot_identity: dict | None = None) -> TrainedPoseModel:
    """Load and verify a model folder; ``robot_identity`` (if given) must match the model's."""
    from safetensors import SafetensorError, safe_open

    folder = Path(folder)
    doc = read_model_json(folder)
    jpath = folder / METADATA
    wpath = folder / WEIGHTS
    if not wpath.is_file():
        raise ModelError("missing", file=wpath)
    if sha256_file(wpath) != doc["weights_sha256"]:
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
    if not isinstance(arch, dict) or not isinstance(doc["normalization"], dict):
        raise ModelError("not an object", file=jpath, field="architecture")
    try:
        kind = kinds.kind_of_architecture(arch)
    except InputError as err:
        raise ModelError(err.message, file=jpath, field=err.field) from None
    try:
        spec = kind.spec.from_dict({**arch, **doc["normalization"]})
    except (TypeError, ValueError) as err:
        raise ModelError(f"bad architecture ({err})", file=jpath, field="architecture") from None
    expected = spec.tensor_shapes()
    ens = doc.get("ensemble")
    if ens is not None:
        size = ens.get("members") if isinstance(ens, dict) else None
        if not isinstance(size, int) or size < 2:
            raise ModelError("needs members >= 2", file=jpath, field="ensemble.members")
        expected = {
            member_prefix(k) + name: shape
            for k in range(size)
            for name, shape in spec.tensor_shapes().items()
        }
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
    if ens is None:
        return kind.evaluator.from_weights(
            spec, arrays, robot_identity=identity, training_range=(lo, hi), meta=doc["meta"]
        )
    members = []
    for k in range(ens["members"]):
        p = member_prefix(k)
        mine = {name[len(p) :]: a for name, a in arrays.items() if name.startswith(p)}
        members.append(
            kind.evaluator.from_weights(
                spec, mine, robot_identity=identity, training_range=(lo, hi), meta=doc["meta"]
            )
        )
    point = ens.get("point", "mean")
    if point not in POINTS:
        raise ModelError(f"{point!r} not in {list(POINTS)}", file=jpath, field="ensemble.point")
    calibration = ens.get("calibration")
    if calibration is not None and not isinstance(calibration, dict):
        raise ModelError("not an object", file=jpath, field="ensemble.calibration")
    return EnsemblePoseModel(
        members,
        robot_identity=identity,
        training_range=(lo, hi),
        calibration=calibration,
        meta=doc["meta"],
        point=point,
    )
