"""controller — control design, the closed loop, sensorless calibration and offline replay.

Faces: ``from controller import ServoLoop, build_loop`` (``controller.servo_loop``), imported on
first use so that ``import controller`` stays light.
"""

__all__ = ["ServoLoop", "build_loop"]


def __getattr__(name: str):
    if name in __all__:
        from controller import servo_loop

        return getattr(servo_loop, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
