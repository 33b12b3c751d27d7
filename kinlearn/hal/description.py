"""What a robot says about itself: controls, units, limits, home, control period."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from kinlearn.fileio import sha256_bytes
from kinlearn.hal.feasible_set import FeasibleSet


@dataclass(frozen=True)
class RobotDescription:
    """A robot's static description, as its config states it and its backend reports it.

    All limit arrays have one entry per control. Position limits are
    ``lower <= theta <= upper``; velocity, acceleration and jerk limits are
    symmetric magnitudes (units per s, s², s³).

    The *identity* of a robot is its name, its control names and a hash of its
    limits: it is stored in datasets and models and checked wherever two meet.
    It does not depend on the backend, so a model learnt on the simulated
    ``iiwa14`` drives the ``iiwa14`` behind a Zenoh driver.

    ``feasible`` (optional): the polytope the commands must also lie in
    (:mod:`kinlearn.hal.feasible_set`, e.g. a tendon robot's pretension and strain limits);
    it is part of the limits (and so of the identity) when present.
    """

    name: str
    control_names: tuple[str, ...]
    units: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    home: np.ndarray
    control_period: float
    revolute: tuple[bool, ...]
    feasible: FeasibleSet | None = None

    def __post_init__(self):
        n = len(self.control_names)
        for key in ("lower", "upper", "velocity", "acceleration", "jerk", "home"):
            array = np.array(getattr(self, key), dtype=np.float64, copy=True)
            if array.shape != (n,):
                raise ValueError(f"{key}: expected {n} values, got {array.shape}")
            array.setflags(write=False)
            object.__setattr__(self, key, array)
        object.__setattr__(self, "control_names", tuple(self.control_names))
        object.__setattr__(self, "units", tuple(self.units))
        object.__setattr__(self, "revolute", tuple(bool(r) for r in self.revolute))
        if self.feasible is not None and self.feasible.dof != n:
            raise ValueError(f"feasible: {self.feasible.dof} columns, expected {n}")

    @property
    def dof(self) -> int:
        return len(self.control_names)

    def limits_dict(self) -> dict:
        return {
            "lower": self.lower.tolist(),
            "upper": self.upper.tolist(),
            "velocity": self.velocity.tolist(),
            "acceleration": self.acceleration.tolist(),
            "jerk": self.jerk.tolist(),
        }

    def limits_hash(self) -> str:
        """SHA-256 (16 hex digits) of the limits, rounded to 1e-9 so text round trips agree
        (the feasible set's rows too, when there is one)."""
        rounded = {k: [round(v, 9) for v in vals] for k, vals in self.limits_dict().items()}
        if self.feasible is not None:
            f = self.feasible
            rounded["feasible_A"] = [round(float(v), 9) for v in f.A.ravel()]
            rounded["feasible_b"] = [round(float(v), 9) for v in f.b]
        text = json.dumps(rounded, sort_keys=True)
        return sha256_bytes(text.encode())[:16]

    def identity(self) -> dict:
        return {
            "name": self.name,
            "controls": list(self.control_names),
            "limits_hash": self.limits_hash(),
        }

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "control_names": list(self.control_names),
            "units": list(self.units),
            **self.limits_dict(),
            "home": self.home.tolist(),
            "control_period": self.control_period,
            "revolute": list(self.revolute),
        }

    @classmethod
    def from_dict(cls, data: dict) -> RobotDescription:
        """From :meth:`to_dict` (which carries no feasible set: a driver's description of a
        robot with one is checked against its config, which has it)."""
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k != "feasible"})

    def within_limits(self, theta: np.ndarray, *, tol: float = 1e-9) -> bool:
        """Inside the position limits and, if the robot has one, the feasible set."""
        theta = np.asarray(theta, dtype=np.float64)
        inside = bool(np.all(theta >= self.lower - tol) and np.all(theta <= self.upper + tol))
        if inside and self.feasible is not None:
            return bool(self.feasible.contains(theta, tol=tol))
        return inside


def check_identity(expected: dict, actual: dict, *, what: str, against: str) -> None:
    """Raise ``ModelError``-like ``InputError`` when two robot identities differ."""
    from kinlearn.errors import InputError

    for key in ("name", "controls", "limits_hash"):
        if expected.get(key) != actual.get(key):
            raise InputError(
                f"robot identity mismatch on {key!r}: {what} has {expected.get(key)!r}, "
                f"{against} has {actual.get(key)!r}",
                field=f"robot.{key}",
            )
