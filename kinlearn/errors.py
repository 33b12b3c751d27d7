"""The small exception hierarchy of kinlearn.

Every error the library raises on purpose derives from :class:`KinlearnError`,
and carries the process exit code the CLI uses for it (see DESIGN.md):

- ``2`` bad input: :class:`InputError` and its children (config, path, dataset, model).
- ``1`` a failure while running: :class:`RuntimeFailure` and its children
  (robot link lost, IK diverged, lifecycle misuse).
- ``143`` terminated: :class:`Terminated` (SIGTERM), like ``KeyboardInterrupt`` (130) a
  ``BaseException``, so that no ``except Exception`` swallows it.

The CLI prints ``str(error)`` as one line and exits with ``error.exit_code``.
"""

from __future__ import annotations

from pathlib import Path


class KinlearnError(Exception):
    """Base class of every kinlearn error."""

    exit_code: int = 1


class InputError(KinlearnError):
    """Bad input: names the file and the field when it knows them.

    ``str()`` gives ``"<file>: <field>: <message>"`` with the unknown parts left out.
    """

    exit_code = 2

    def __init__(self, message: str, *, file: str | Path | None = None, field: str | None = None):
        self.message = message
        self.file = str(file) if file is not None else None
        self.field = field
        super().__init__(self.__str__())

    def __str__(self) -> str:
        parts = [p for p in (self.file, self.field) if p]
        return ": ".join([*parts, self.message])


class ConfigError(InputError):
    """A robot config, path.yaml or training setting is invalid."""


class DatasetError(InputError):
    """A dataset folder is missing, truncated, edited or does not fit the request."""


class ModelError(InputError):
    """A model folder is missing, corrupted or belongs to another robot."""


class RuntimeFailure(KinlearnError):
    """Something failed while running (exit code 1)."""

    exit_code = 1


class TrainingDiverged(RuntimeFailure):
    """A fit produced no finite validation loss."""


class LifecycleError(RuntimeFailure):
    """A HAL call made in the wrong lifecycle state (e.g. ``write()`` before ``activate()``)."""


class LimitError(RuntimeFailure):
    """A command outside the robot's limits; nothing was sent."""


class LinkLostError(RuntimeFailure):
    """The robot or sensor stopped answering, or its link dropped."""


class IKError(RuntimeFailure):
    """Inverse kinematics diverged or cannot reach the target."""


class Terminated(BaseException):
    """SIGTERM arrived (raised by the CLI's handler, exit code 143 = 128 + SIGTERM)."""

    exit_code = 143
