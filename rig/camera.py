"""The camera interface: a source of :class:`rig.frame.Frame`."""

from __future__ import annotations

from abc import ABC, abstractmethod

from rig.frame import Frame


class Camera(ABC):
    """A source of frames. ``read`` raises :class:`rig.errors.CameraError` on a lost device.

    Implementations: ``OpenCVCamera`` (device index or video file), ``rig.sim.SimCamera``,
    ``ReplayCamera`` (frames from a recording).
    """

    @abstractmethod
    def read(self) -> Frame:
        """The newest frame."""

    @abstractmethod
    def close(self) -> None:
        """Release the device."""

    def __enter__(self) -> "Camera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
