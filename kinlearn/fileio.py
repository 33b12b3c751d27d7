"""``to_jsonable``: numpy arrays/scalars, paths and non-finite floats → plain JSON values."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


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
