"""Recordings made by the real loop on the simulated rig, for the replay tests.

``python tests/replay_helpers.py OUT.rrd N_TARGETS [--forever] [--mock] [--realtime]`` records a
run (the SIGKILL test kills a real-time one mid-way). The sensor is the shipped ``sim`` model where it is installed; otherwise
:class:`MockSensor`, a stand-in that reads the simulator's truth and adds noise (blind, with a
large σ, where the tendon is slack), clearly not a camera sensor.
"""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np


class MockSensor:
    """Stand-in for ``i2j.JointSensor`` (used where no trained model is installed, and by the
    calibration tests): the simulator's true joint plus white noise of σ ``noise``; blind (0, with
    σ 0.5 rad) where joint b's tendon is slack, as the camera is. It reads the truth, so it is no
    test of vision."""

    joints = ["a", "b"]

    def __init__(self, truth, noise: float = 0.03, seed: int = 0, at_exposure=None) -> None:
        self.truth, self.noise, self.rng = truth, noise, np.random.default_rng(seed)
        self.at_exposure = at_exposure  # optional: image time (s) -> the truth the camera exposed
        self.name = "mock"

    def measure(self, frame):
        from rig.sim.arm import in_slack

        q = self.at_exposure(frame.t) if self.at_exposure else self.truth()
        out, s = {}, {}
        for n, v in q.items():
            blind = n == "b" and in_slack(q)
            s[n] = 0.5 if blind else self.noise
            out[n] = (0.0 if blind else v) + self.rng.normal(0, 0.01 if blind else self.noise)
        return SimpleNamespace(t=frame.t, q=out, sigma=s, frame_index=frame.index, latency=0.0)


def shipped_sim_sensor():
    """The shipped ``sim`` model, or None where it is not installed."""
    try:
        from i2j.sensor import JointSensor

        return JointSensor.load("sim")
    except Exception:
        return None


def record_run(path, targets: int = 3, seed: int = 0, forever: bool = False, size=(96, 66), timeout: float = 3.0,
               sensor: str = "auto", realtime: bool = False) -> dict:
    """Run the loop (``controller.servo_loop.build_loop``) to ``targets`` random targets of joint b
    with a Rerun recording at ``path``. Returns ``{"frames", "sensor"}``."""
    from controller.servo_loop import build_loop
    from rig.assembly import open_rig
    from rig.load import load_rig
    from rig.telemetry import Recorder

    cfg = load_rig("sim")
    sens = None if sensor == "mock" else shipped_sim_sensor()
    kind = "sim" if sens is not None else "mock"
    if kind == "mock":  # small images: the stand-in does not look at them
        cfg.camera.width, cfg.camera.height = size
    with open_rig(cfg, seed=seed, realtime=realtime) as rig:
        if sens is None:
            sens = MockSensor(rig.truth)
        with Recorder(path, joints=["a", "b"]) as rec:
            loop = build_loop(rig, sens, recorder=rec)
            rng = np.random.default_rng(seed + 1)
            k = 0
            while forever or k < targets:
                loop.run({"a": 10.68, "b": float(rng.uniform(-3.0, -0.4))}, timeout=timeout)
                print(f"target {k} frames {loop.frames}", flush=True)
                k += 1
            return {"frames": loop.frames, "sensor": kind}


if __name__ == "__main__":
    record_run(sys.argv[1], int(sys.argv[2]), forever="--forever" in sys.argv,
               sensor="mock" if "--mock" in sys.argv else "auto", realtime="--realtime" in sys.argv)
