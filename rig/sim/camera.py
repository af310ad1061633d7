"""The simulated camera: renders the arm at its true shape, at a fixed frame rate of the rig's clock."""

from __future__ import annotations

import math
from collections import deque
from typing import Callable

import numpy as np

from rig.camera import Camera
from rig.errors import CameraError
from rig.frame import Frame
from rig.sim.arm import ArmParams
from rig.sim.clock import SimClock
from rig.sim.render import render


class SimCamera(Camera):
    """A camera that films the simulated arm.

    Frame k is exposed at t_k = t_start + k / fps (s on ``clock``): at that instant the camera takes
    ``arm_state()`` (the true joint values, rad). The frame is delivered ``latency`` s later; each
    frame is lost with probability ``drop``. ``read()`` returns the oldest frame not yet returned
    that is already delivered, waiting (advancing the clock) for the next one when none is; a
    consumer that fell more than ``buffer`` frames behind gets the newest ones only, as from a
    newest-frame grabber. In simulated time each ``read()`` of a consumer that keeps up therefore
    advances the clock by exactly 1 / fps.

    Args:
        arm_state: callable giving the true joint values now, ``{name: rad}``.
        clock: the rig's clock.
        width, height: image size, px.
        fps: frame rate, Hz.
        seed: seeds randomisation, noise and drops; the same seed gives the same frames.
        randomize: domain randomisation (see :mod:`rig.sim.render`).
        latency: delivery delay after exposure, s (≥ 0).
        drop: probability that a frame is lost (0 ≤ drop < 1).
        noise: sensor noise σ, grey levels.
        buffer: frames kept for a slow consumer.
    """

    def __init__(self, arm_state: Callable[[], dict[str, float]], clock: SimClock, width: int = 480, height: int = 330,
                 fps: float = 30.0, seed: int = 0, randomize: bool = False, latency: float = 0.0, drop: float = 0.0,
                 *, noise: float = 0.0, buffer: int = 2, params: ArmParams | None = None) -> None:
        if width < 16 or height < 16:
            raise CameraError(f"simulated camera: image size {width}x{height} is too small (at least 16x16)")
        if not fps > 0 or not math.isfinite(fps):
            raise CameraError(f"simulated camera: fps = {fps} must be a positive number")
        if latency < 0:
            raise CameraError(f"simulated camera: latency = {latency} s must be ≥ 0")
        if not 0.0 <= drop < 1.0:
            raise CameraError(f"simulated camera: drop = {drop} must be in [0, 1)")
        self.arm_state, self.clock = arm_state, clock
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.seed, self.randomize, self.latency, self.drop = int(seed), bool(randomize), float(latency), float(drop)
        self.noise, self.params = float(noise), params
        self._drop_rng = np.random.default_rng([self.seed, 7])
        self._t0 = clock.now()
        self._k = 0                      # next exposure to schedule
        # Frames in flight (exposed, not yet delivered) plus ``buffer`` delivered ones wait here.
        in_flight = int(math.ceil(self.latency * self.fps)) + 1
        self._ready: deque[tuple[int, float, dict[str, float]]] = deque(maxlen=max(1, int(buffer)) + in_flight)
        self._closed = False
        self.stats = {"exposed": 0, "dropped": 0, "delivered": 0}
        self._schedule()

    def _exposure_time(self, k: int) -> float:
        return self._t0 + k / self.fps

    def _schedule(self) -> None:
        k = self._k
        self._k += 1
        self.clock.at(self._exposure_time(k), lambda: self._expose(k))

    def _expose(self, k: int) -> None:
        if self._closed:
            return
        self.stats["exposed"] += 1
        if self.drop and self._drop_rng.random() < self.drop:
            self.stats["dropped"] += 1
        else:
            self._ready.append((k, self._exposure_time(k), dict(self.arm_state())))
        self._schedule()

    def read(self) -> Frame:
        """The next frame (see the class docstring); its ``t`` is the exposure time, s."""
        if self._closed:
            raise CameraError("simulated camera: read() after close()")
        while True:
            now = self.clock.now()
            if self._ready and self._ready[0][1] + self.latency <= now:
                k, t, q = self._ready.popleft()
                break
            due = (self._ready[0][1] if self._ready else self._exposure_time(self._k - 1)) + self.latency
            self.clock.sleep_until(max(due, now))
        img = self.image_at(q, k)
        self.stats["delivered"] += 1
        return Frame(image=img, t=t, index=k)

    def image_at(self, q: dict[str, float], k: int = 0) -> np.ndarray:
        """The image [H, W, 3] BGR uint8 this camera takes of the arm at joint values ``q`` (rad) as
        its frame ``k`` (which seeds randomisation and noise): a picture at a known true pose."""
        rng = np.random.default_rng([self.seed, k]) if (self.randomize or self.noise > 0) else None
        return render(q, self.width, self.height, randomize=self.randomize, rng=rng, noise=self.noise, params=self.params)

    def close(self) -> None:
        self._closed = True
