"""A camera frame: the unit that flows from a camera to the sensor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One image from a camera.

    Attributes:
        image: ``[H, W, 3]`` uint8, BGR (OpenCV's order).
        t: capture time, s, on the camera's clock (``time.monotonic`` for real cameras,
            simulated time for the simulated rig).
        index: frame number from the camera's start, counting dropped frames.
    """

    image: np.ndarray
    t: float
    index: int
