"""i2j — a fixed camera as a joint sensor for a tendon-driven continuum arm.

The image-to-joint network (the CRV 2024 paper's modified VGG-16 and a real-time default that
also reports its uncertainty), its training, evaluation and session adaptation, and the runtime
``JointSensor``. Imports torch, numpy, OpenCV and ``rig`` (for data formats) only.
"""

try:
    from importlib.metadata import version as _version

    __version__ = _version("i2j")
except Exception:  # running from a source tree that is not installed
    __version__ = "0.1.0"
