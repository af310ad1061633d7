"""Errors of the physical boundary.

Every error a user can cause or fix (a bad file, a missing servo, a lost camera) is an
:class:`I2JError`. Each carries an ``exit_code`` that the command line returns: 2 for bad input
or usage, 1 for a run that failed (hardware that stopped answering, a target not reached).
Messages name the thing (file, row, port, servo id) and say what to do next.

Other packages define their own errors with the same ``exit_code`` attribute rather than import
this module (``estimation/`` may import nothing of the project); the command line only looks at
the attribute.
"""

from __future__ import annotations


class I2JError(Exception):
    """Base of every user-facing error of the project's rig layer."""

    exit_code: int = 2


class DatasetError(I2JError, ValueError):
    """A data set on disk is missing, malformed or inconsistent."""


class RigFileError(I2JError, ValueError):
    """A rig file (TOML) is missing, malformed, or names unknown keys or impossible values."""


class HardwareError(I2JError, RuntimeError):
    """A part of the rig (servo, camera, gripper) is missing or stopped answering."""

    exit_code = 1


class ServoError(HardwareError):
    """A servo is missing, silent, of the wrong model, or reports an error bit."""


class CameraError(HardwareError):
    """A camera cannot be opened or stopped delivering frames."""


class RecordingError(I2JError, ValueError):
    """A telemetry recording cannot be read (missing, truncated beyond use, other version)."""


class FrameTimeout(CameraError):
    """No new frame within the time a reader asked to wait (``read(timeout=)``): the camera may
    still come back; a loop predicts meanwhile and its watchdog decides (not a lost device)."""


class PortLostError(ServoError):
    """The serial adapter went away while in use (unplugged, hung up): every servo on it is out of reach."""


class FaultError(I2JError, ValueError):
    """A fault to inject (``--inject``) that is malformed or not possible on this rig (exit status 2)."""
