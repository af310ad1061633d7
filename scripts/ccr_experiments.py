"""What each idea buys on the real photographs (joint b), trained on 0–699, validated on 700–799.

Usage (outside the checkout for the data; minutes per row on 2 CPU cores):

    i2j dataset import --format ccr PATH/TO/ccr-real --out /tmp/ccr-real
    nice -n 5 python scripts/ccr_experiments.py --data /tmp/ccr-real --cache /tmp/i2j-cache [--only NAME,...]

Each row: MAE of joint b on 700–799, the share of errors inside 2σ (σ uncalibrated, and
calibrated by the scale factor fitted on the forward split 0–599 → 600–699 where that row
asks for it), and session adaptation from 700–719 tested on 720–799. Rows are appended to
``--out`` (JSON lines) and printed as a Markdown table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from i2j.adapt import AdaptConfig, adapt_model  # noqa: E402
from i2j.models import build_model  # noqa: E402
from i2j.preprocess import Preprocess  # noqa: E402
from i2j.train import TrainConfig, calibrate, fit, load_inputs, predict_arrays  # noqa: E402
from rig.dataset import Dataset  # noqa: E402

B = 1  # joint b's column
FULL = Preprocess(128, 96, "area", None, "bgr")
CROP = Preprocess(128, 96, "area", (0.25, 0.0, 1.0, 0.8), "bgr")  # the supportive arm's region
CROP_S = Preprocess(64, 48, "area", (0.25, 0.0, 1.0, 0.8), "bgr")
CROP_L = Preprocess(192, 144, "area", (0.25, 0.0, 1.0, 0.8), "bgr")


def cached(ds, pre: Preprocess, cache: Path) -> np.ndarray:
    key = hashlib.sha1(json.dumps(pre.to_dict(), sort_keys=True).encode()).hexdigest()[:10]
    f = cache / f"ccr-{len(ds)}-{key}.npy"
    if f.exists():
        return np.load(f)
    cache.mkdir(parents=True, exist_ok=True)
    X = load_inputs(ds, range(len(ds)), pre)
    np.save(f, X)
    return X


# name → (preprocess, train range, TrainConfig overrides, seeds)
EXPERIMENTS = {
    "base_all_uniform": (FULL, (0, 700), dict(recency_halflife=None, jitter=0.0, augment=[])),
    "recency150": (FULL, (0, 700), dict(recency_halflife=150.0, jitter=0.0, augment=[])),
    "only_400_699": (FULL, (400, 700), dict(recency_halflife=None, jitter=0.0, augment=[])),
    "crop": (CROP, (0, 700), dict(recency_halflife=150.0, jitter=0.0, augment=[])),
    "crop_jitter": (CROP, (0, 700), dict(recency_halflife=150.0, jitter=1.0, augment=[])),
    "crop_jitter_400": (CROP, (400, 700), dict(recency_halflife=150.0, jitter=1.0, augment=[])),
    "crop_jitter_h80": (CROP, (0, 700), dict(recency_halflife=80.0, jitter=1.0, augment=[])),
    "crop_small": (CROP_S, (0, 700), dict(recency_halflife=150.0, jitter=1.0, augment=[])),
    "crop_large": (CROP_L, (0, 700), dict(recency_halflife=150.0, jitter=1.0, augment=[])),
    "crop_jitter_perturb": (CROP, (0, 700), dict(recency_halflife=150.0, jitter=1.0, augment=None)),
}


def run(name, ds, Y, cache, epochs, seed):
    pre, (lo, hi), over = EXPERIMENTS[name]
    X = cached(ds, pre, cache)
    cfg = TrainConfig.from_preset("default", epochs=epochs, seed=seed, threads=2, **over)
    torch.manual_seed(seed)
    model = build_model("fast", Y.shape[1], pre)
    t0 = time.time()
    fit(model, pre, X[lo:hi], Y[lo:hi], cfg, val=None, progress=False)
    secs = time.time() - t0
    v, s = predict_arrays(model, pre, X[700:800])
    err = np.abs(v[:, B] - Y[700:800, B])
    z = err / s[:, B]
    row = {"name": name, "seed": seed, "epochs": epochs, "train": f"{lo}:{hi}", "train_s": round(secs, 1),
           "mae_b": float(err.mean()), "median_b": float(np.median(err)), "cover2s_raw": float(np.mean(z <= 2)),
           "gain_fit_b": float(np.polyfit(v[:, B], Y[700:800, B], 1)[0])}
    # adaptation: first 20 of 700-799, test on the other 80
    for steps in (0, 60):
        m2, info = adapt_model(model, pre, X[700:720], Y[700:720], AdaptConfig(head_steps=steps))
        va, sa = predict_arrays(m2, pre, X[720:800])
        ea = np.abs(va[:, B] - Y[720:800, B])
        sc = info["sigma_scale"][B]
        row[f"adapt{steps}_mae_b"] = float(ea.mean())
        row[f"adapt{steps}_lt005"] = float(np.mean(ea < 0.05))
        row[f"adapt{steps}_cover2s"] = float(np.mean(ea <= 2 * sc * sa[:, B]))
    return row, model


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--cache", default="/tmp/i2j-cache")
    ap.add_argument("--only")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--out", default="ccr_experiments.jsonl")
    a = ap.parse_args()
    torch.set_num_threads(2)
    ds = Dataset(a.data)
    Y = ds.labels()
    names = a.only.split(",") if a.only else list(EXPERIMENTS)
    for name in names:
        for seed in [int(s) for s in a.seeds.split(",")]:
            row, _ = run(name, ds, Y, Path(a.cache), a.epochs, seed)
            print(json.dumps(row), flush=True)
            with open(a.out, "a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
