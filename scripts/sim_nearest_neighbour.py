"""Issue 3's check at full size: a 1-nearest-neighbour regressor in pixel space, trained on one
simulated data set, predicts the joints of a set of another seed (MAE, rad, outside tendon slack).

    python scripts/sim_nearest_neighbour.py --n-train 2500 --n-test 200 [--setpoints] [--randomize]

Images are acquired with the real acquisition code (rig.acquisition) at 480×330, turned grey and
downscaled to 48×33 (area averaging); the distance is Euclidean. "Outside slack" leaves out test
samples whose true b lies within 0.15 rad of a slack zone (rig.sim.arm.in_slack).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from rig import Dataset
from rig.acquisition import acquire, random_targets
from rig.assembly import open_rig
from rig.sim import A_SETPOINTS, default_rig, in_slack


def features(ds: Dataset, size=(48, 33)) -> np.ndarray:
    return np.stack([cv2.resize(cv2.cvtColor(ds.image(i), cv2.COLOR_BGR2GRAY), size, interpolation=cv2.INTER_AREA).ravel()
                     for i in range(len(ds))]).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n-train", type=int, default=2500)
    ap.add_argument("--n-test", type=int, default=200)
    ap.add_argument("--size", default="480x330")
    ap.add_argument("--setpoints", action="store_true", help="joint a at the five real set-points")
    ap.add_argument("--randomize", action="store_true", help="domain randomisation on both sets")
    ap.add_argument("--seeds", default="0,1", help="train seed, test seed")
    a = ap.parse_args()
    w, h = (int(x) for x in a.size.split("x"))
    s_train, s_test = (int(x) for x in a.seeds.split(","))
    cfg = default_rig()
    cfg.camera.width, cfg.camera.height = w, h
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        sets = {}
        for name, seed, n in (("train", s_train, a.n_train), ("test", s_test, a.n_test)):
            with open_rig(cfg, seed=seed, randomize=a.randomize) as rig:
                acquire(rig, Path(tmp) / name, n, seed=seed, progress=True, fsync=False,
                        targets=random_targets(cfg, seed, {"a": A_SETPOINTS} if a.setpoints else None))
            sets[name] = Dataset(Path(tmp) / name)
        xtr, xte = features(sets["train"]), features(sets["test"])
        d = (xte ** 2).sum(1)[:, None] - 2 * xte @ xtr.T + (xtr ** 2).sum(1)[None]
        pred = sets["train"].labels()[d.argmin(1)]
        truth = sets["test"].labels()
        outside = np.array([not in_slack({"b": b}, margin=0.15) for b in sets["test"].labels(true=True)[:, 1]])
    err = np.abs(pred - truth)
    out = {"n_train": a.n_train, "n_test": a.n_test, "size": [w, h], "targets": "setpoints" if a.setpoints else "uniform",
           "randomize": a.randomize, "outside_slack": int(outside.sum()),
           "mae_outside_slack": {"a": float(err[outside, 0].mean()), "b": float(err[outside, 1].mean())},
           "mae_inside_slack": {"a": float(err[~outside, 0].mean()), "b": float(err[~outside, 1].mean())},
           "wall_s": time.perf_counter() - t0}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
