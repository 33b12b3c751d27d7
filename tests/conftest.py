"""Shared test settings: headless rendering, bounded threads, a repo-root fixture.

``make test`` runs the suite in two parts: every test not marked ``realtime`` in two
pytest-xdist workers (one thread each: the CI has 2 cores), then the ``realtime`` ones
alone, since they judge latencies, lags and pacing against the wall clock and a second
worker's load would fail them for nothing. Every test under ``tests/drivers`` is
``realtime`` (processes on a 1 kHz cycle); others carry the mark themselves.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
#: one thread per xdist worker (two workers on two cores), two when run alone
THREADS = 1 if os.environ.get("PYTEST_XDIST_WORKER") else 2
os.environ.setdefault("OMP_NUM_THREADS", str(THREADS))

REPO = Path(__file__).resolve().parents[1]
KINLEARN = [sys.executable, "-m", "kinlearn.cli.main"]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    try:
        import torch
    except ImportError:  # pragma: no cover
        yield
        return
    torch.set_num_threads(THREADS)
    yield


def pytest_collection_modifyitems(config, items):
    drivers = REPO / "tests" / "drivers"
    for item in items:
        if drivers in Path(item.fspath).parents:
            item.add_marker(pytest.mark.realtime)
