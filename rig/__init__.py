"""rig — the physical boundary of i2j: servos, cameras, the gripper, the simulated rig, data sets
and telemetry files. Imports numpy, OpenCV, dynamixel-sdk, pyserial and rerun only; never torch,
never the other packages of i2j."""

from rig.camera import Camera
from rig.dataset import Dataset, DatasetWriter, Sample
from rig.errors import CameraError, DatasetError, HardwareError, I2JError, RecordingError, RigFileError, ServoError
from rig.frame import Frame
from rig.rigfile import RigConfig, load_rig
from rig.servo import Servo

__all__ = [
    "Camera", "CameraError", "Dataset", "DatasetError", "DatasetWriter", "Frame", "HardwareError", "I2JError",
    "RecordingError", "RigConfig", "RigFileError", "Sample", "Servo", "ServoError", "load_rig",
]
