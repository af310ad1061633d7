"""A camera that plays back the frames of a recording (``camera/image`` of a Rerun ``.rrd``)."""

from __future__ import annotations

import os

from rig.camera import Camera
from rig.errors import CameraError
from rig.frame import Frame
from rig.telemetry import IMAGE_PATH, Recording, read_recording


class ReplayCamera(Camera):
    """The recorded camera frames as :class:`rig.Frame` s, in frame order, as fast as they are read.

    ``Frame.t`` is the recorded ``time`` (s) and ``Frame.index`` the recorded ``frame`` number.
    ``read`` raises :class:`rig.errors.CameraError` at the end of the recording. ``truncated`` says
    whether the file was cut short (its frames are read as far as they go).

    Args:
        source: an ``.rrd`` path or a :class:`rig.telemetry.Recording` already read.
    """

    def __init__(self, source: str | os.PathLike | Recording):
        self.recording = source if isinstance(source, Recording) else read_recording(source)
        if IMAGE_PATH not in self.recording or not len(self.recording[IMAGE_PATH]):
            raise CameraError(f"recording {self.recording.path} has no camera images ({IMAGE_PATH}); "
                              "record with images on to replay them")
        self._stream = self.recording[IMAGE_PATH]
        self._i = 0
        self._closed = False

    @property
    def truncated(self) -> bool:
        return self.recording.truncated

    def __len__(self) -> int:
        return len(self._stream)

    def read(self) -> Frame:
        if self._closed:
            raise CameraError(f"replay of {self.recording.path} is closed")
        if self._i >= len(self._stream):
            raise CameraError(f"end of recording {self.recording.path}: all {len(self._stream)} camera frames "
                              "were read" + (" (the file was cut short)" if self.truncated else ""))
        i = self._i
        self._i += 1
        return Frame(self._stream.image(i), float(self._stream.times[i]), int(self._stream.frames[i]))

    def __iter__(self):
        while self._i < len(self._stream):
            yield self.read()

    def rewind(self) -> None:
        self._i = 0

    def close(self) -> None:
        self._closed = True
