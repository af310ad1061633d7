"""A camera seen through the paper's image perturbations, with bursts of occlusion: the bench's
hostile camera (``i2j bench loop``).

Every frame of the wrapped camera goes through ``i2j.perturb.perturb(image, name, rng)`` with the
perturbation chosen at construction (one of ``i2j.perturb.PERTURBATIONS``, or None for none),
and, during an *occlusion burst*, additionally through ``occlusions`` occlusion squares. Bursts
start at random (probability ``burst_rate`` per frame outside a burst) and last ``burst_frames``
frames: the sensor loses the arm for a while, the filter must reject or discount it, and the
watchdog must stop the servos if the estimate goes stale.
"""

from __future__ import annotations

import numpy as np

from rig.camera import Camera
from rig.frame import Frame


class PerturbedCamera(Camera):
    """Wraps a ``rig.Camera``; ``read()`` returns the perturbed frame (same time and index)."""

    def __init__(self, camera: Camera, perturbation: str | None, *, seed: int = 0, burst_rate: float = 0.03,
                 burst_frames: int = 6, occlusions: int = 3) -> None:
        from i2j.perturb import PERTURBATIONS

        if perturbation is not None and perturbation not in PERTURBATIONS:
            raise ValueError(f"perturbation {perturbation!r} is not one of {PERTURBATIONS}")
        self.camera, self.perturbation = camera, perturbation
        self.rng = np.random.default_rng(seed)
        self.burst_rate, self.burst_frames, self.occlusions = float(burst_rate), int(burst_frames), int(occlusions)
        self._burst_left = 0
        self.stats = {"frames": 0, "occluded": 0, "bursts": 0}

    def __getattr__(self, item):  # fps, latency, width ... of the wrapped camera
        if item == "camera":
            raise AttributeError(item)
        return getattr(self.camera, item)

    def read(self) -> Frame:
        from i2j.perturb import perturb

        f = self.camera.read()
        img = f.image
        if self.perturbation is not None:
            img = perturb(img, self.perturbation, self.rng)
        if self._burst_left == 0 and self.burst_rate > 0 and self.rng.random() < self.burst_rate:
            self._burst_left = self.burst_frames
            self.stats["bursts"] += 1
        if self._burst_left > 0:
            self._burst_left -= 1
            self.stats["occluded"] += 1
            for _ in range(self.occlusions):
                img = perturb(img, "occlusion", self.rng)
        self.stats["frames"] += 1
        return Frame(img, f.t, f.index)

    def close(self) -> None:
        self.camera.close()
