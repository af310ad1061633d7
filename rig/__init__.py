"""rig — the physical boundary of i2j: servos, cameras, the gripper, the simulated rig, data sets
and telemetry files. Imports numpy, OpenCV, dynamixel-sdk, pyserial and rerun only; never torch,
never the other packages of i2j.

Faces: ``from rig import Dataset, load_rig, open_rig``. ``open_rig`` and ``Rig``
(``rig.assembly``) are imported on first use, so ``import rig`` does not load the simulator.
"""

from rig.camera import Camera
from rig.dataset import Dataset, DatasetWriter, Sample
from rig.errors import CameraError, DatasetError, HardwareError, I2JError, RecordingError, RigFileError, ServoError
from rig.frame import Frame
from rig.load import load_rig
from rig.rigfile import RigConfig
from rig.servo import Servo

__all__ = [
    "Camera", "CameraError", "Dataset", "DatasetError", "DatasetWriter", "Frame", "HardwareError", "I2JError",
    "RecordingError", "Rig", "RigConfig", "RigFileError", "Sample", "Servo", "ServoError", "load_rig", "open_rig",
]


def __getattr__(name: str):
    if name in ("open_rig", "Rig"):
        import rig.assembly

        return getattr(rig.assembly, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
