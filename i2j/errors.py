"""Errors of the image-to-joint network layer.

Each carries ``exit_code`` (2: bad input or usage), which the command line returns after one
stderr line. i2j may import ``rig``; these derive from :class:`rig.errors.I2JError` so a caller
can catch every user-facing error of the project with one class.
"""

from __future__ import annotations

from rig.errors import I2JError


class NetError(I2JError):
    """Base of the errors of i2j's network layer."""

    exit_code = 2


class CheckpointError(NetError, ValueError):
    """A checkpoint or weights file is missing, not a checkpoint, or does not fit the model."""


class SensorError(NetError, ValueError):
    """An image handed to the sensor is not a BGR uint8 frame [H, W, 3]."""


class TrainError(NetError, ValueError):
    """Training cannot start: bad ranges, unknown preset or architecture, too few samples."""


class ArchitectureError(NetError, ValueError):
    """An unknown architecture name, or one that needs a package that is not installed."""


class EvaluationError(I2JError, ValueError):
    """An evaluation that cannot run as asked: joints missing from the data, empty ranges, bad flags."""

    exit_code = 2
