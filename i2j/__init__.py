"""i2j — a fixed camera as a joint sensor for a tendon-driven continuum arm.

Three parts that import one way: :mod:`i2j.sensor` (the runtime ``JointSensor``: checkpoints,
preprocessing, the networks, the read-out stages) ← :mod:`i2j.learn` (training, adaptation, the
fits of the read-out stages) ← :mod:`i2j.evaluate` (metrics, evaluation, the paper's
experiments, reports); :mod:`i2j.cli` is the command line over all four packages. Imports torch,
numpy, OpenCV and ``rig`` (for data formats) only.

``from i2j import JointSensor`` loads the runtime (and torch) on first use; ``import i2j`` alone
stays light, so the command line starts fast.
"""

try:
    from importlib.metadata import version as _version

    __version__ = _version("i2j")
except Exception:  # running from a source tree that is not installed
    __version__ = "0.1.0"

_FACES = ("JointSensor", "Measurement")


def __getattr__(name: str):
    if name in _FACES:
        from i2j import sensor

        return getattr(sensor, name)
    raise AttributeError(f"module 'i2j' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_FACES))
