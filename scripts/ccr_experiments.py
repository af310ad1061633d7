"""What each idea buys on the real photographs (joint b), trained on 0–699, validated on 700–799.

Usage (outside the checkout for the data; minutes per row on 2 CPU cores):

    i2j dataset import --format ccr PATH/TO/ccr-real --out WORK/ccr-real
    nice -n 5 python scripts/ccr_experiments.py --data WORK/ccr-real [--cache DIR] [--only NAME,...] [--forward]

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
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from i2j.learn.adapt import AdaptConfig, adapt_model  # noqa: E402

# The adaptation these rows were measured with (docs/sensor.md rows 1-9): a fine-tune of every
# weight, then one line per joint folded into the model. adapt_model's default is now the sides
# correction, which lives in the returned value map, not in the model that predict_arrays runs.
LINE_ADAPT = {"correction": "line", "full_steps": 40}
from i2j.sensor.models import build_model  # noqa: E402
from i2j.sensor.preprocess import Preprocess  # noqa: E402
from i2j.learn.data import load_inputs  # noqa: E402
from i2j.learn.sigma_fit import calibrate  # noqa: E402
from i2j.learn.train import TrainConfig, fit, predict_arrays  # noqa: E402
from rig.dataset import Dataset  # noqa: E402

B = 1  # joint b's column
FULL = Preprocess(64, 48, "area", None, "bgr")
CROP = Preprocess(64, 48, "area", (0.25, 0.0, 1.0, 0.8), "bgr")  # the supportive arm's region
CROP_L = Preprocess(96, 64, "area", (0.25, 0.0, 1.0, 0.8), "bgr")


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
    "full_uniform": (FULL, (0, 700), dict(recency_halflife=None, jitter=0.0, augment=[])),
    "crop_uniform": (CROP, (0, 700), dict(recency_halflife=None, jitter=0.0, augment=[])),
    "crop_recency150": (CROP, (0, 700), dict(recency_halflife=150.0, jitter=0.0, augment=[])),
    "crop_recency150_jitter": (CROP, (0, 700), dict(recency_halflife=150.0, jitter=1.0, augment=[])),
    "crop_400_699_jitter": (CROP, (400, 700), dict(recency_halflife=None, jitter=1.0, augment=[])),
    "crop_600_699_jitter": (CROP, (600, 700), dict(recency_halflife=None, jitter=1.0, augment=[])),
    "crop_recency60_jitter": (CROP, (0, 700), dict(recency_halflife=60.0, jitter=1.0, augment=[])),
    "crop_recency150_jitter_perturb": (CROP, (0, 700), dict(recency_halflife=150.0, jitter=1.0, augment=None)),
    "cropL_recency150_jitter": (CROP_L, (0, 700), dict(recency_halflife=150.0, jitter=1.0, augment=[])),
}


def train_or_load(name, ds, Y, cache, epochs, seed):
    pre, (lo, hi), over = EXPERIMENTS[name]
    X = cached(ds, pre, cache)
    f = cache / "models" / f"{name}-e{epochs}-s{seed}.pt"
    cfg = TrainConfig.from_preset("default", epochs=epochs, seed=seed, threads=1, **over)
    torch.manual_seed(seed)
    model = build_model("fast", Y.shape[1], pre)
    if f.exists():
        d = torch.load(f, weights_only=True)
        model.load_state_dict(d["state_dict"])
        return model, pre, X, d["secs"]
    t0 = time.time()
    fit(model, pre, X[lo:hi], Y[lo:hi], cfg, val=None, progress=False)
    secs = time.time() - t0
    f.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": model.state_dict(), "secs": secs}, f)
    return model.eval(), pre, X, secs


def finetune_all(model, pre, X, Y, steps=40, lr=5e-4, anchor=1e-2, seed=0):
    """Adaptation variant: every weight learns on the few frames, pulled to its old value."""
    import copy
    from i2j.learn.train import jitter as _jitter
    m = copy.deepcopy(model)
    old = [p.detach().clone() for p in m.parameters()]
    opt = torch.optim.Adam(m.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    Yt = torch.as_tensor(Y, dtype=torch.float32)
    sc = m.out_scale.abs()
    m.train()
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.eval()
    for _ in range(steps):
        x = _jitter(pre.tensor(X), g, 0.5)
        v, ls = m(x)
        loss = (((v - Yt) / sc) ** 2).mean() + anchor * sum(((p - q) ** 2).sum() for p, q in zip(m.parameters(), old))
        opt.zero_grad(); loss.backward(); opt.step()
    return m.eval()


def knn_correct(model, pre, Xa, Ya, Xt, k=3):
    """Adaptation variant: add the residuals of the nearest adaptation frames (embedding space)."""
    with torch.no_grad():
        ea = model.embedding(pre.tensor(Xa)).numpy(); et = model.embedding(pre.tensor(Xt)).numpy()
    va, _ = predict_arrays(model, pre, Xa)
    vt, st = predict_arrays(model, pre, Xt)
    r = Ya - va
    d = ((et[:, None] - ea[None]) ** 2).sum(-1)
    nn = np.argsort(d, 1)[:, :k]
    w = 1 / (np.take_along_axis(d, nn, 1) + 1e-6)
    corr = (r[nn] * w[..., None]).sum(1) / w.sum(1)[:, None]
    return vt + corr, st


def run(name, ds, Y, cache, epochs, seed):
    model, pre, X, secs = train_or_load(name, ds, Y, cache, epochs, seed)
    lo, hi = EXPERIMENTS[name][1]
    v, s = predict_arrays(model, pre, X[700:800])
    err = np.abs(v[:, B] - Y[700:800, B])
    z = err / s[:, B]
    row = {"name": name, "seed": seed, "epochs": epochs, "train": f"{lo}:{hi}", "train_s": round(secs, 1),
           "mae_b": float(err.mean()), "median_b": float(np.median(err)), "cover2s_raw": float(np.mean(z <= 2)),
           "gain_fit_b": float(np.polyfit(v[:, B], Y[700:800, B], 1)[0])}
    # adaptation: first 20 of 700-799, test on the other 80
    Xa, Ya, Xt, Yt = X[700:720], Y[700:720], X[720:800], Y[720:800]

    def score(tag, va, sa=None, sc=None):
        ea = np.abs(va[:, B] - Yt[:, B])
        row[f"{tag}_mae_b"] = float(ea.mean())
        row[f"{tag}_lt005"] = float(np.mean(ea < 0.05))
        if sa is not None:
            row[f"{tag}_cover2s"] = float(np.mean(ea <= 2 * sc * sa[:, B]))

    for steps in (0, 60):
        m2, info = adapt_model(model, pre, Xa, Ya, AdaptConfig(head_steps=steps, **LINE_ADAPT))
        va, sa = predict_arrays(m2, pre, Xt)
        score(f"affine_head{steps}", va, sa, info["sigma_scale"][B])
    m3, _ = adapt_model(model, pre, Xa, Ya, AdaptConfig(**LINE_ADAPT))
    score("affine_knn", knn_correct(m3, pre, Xa, Ya, Xt)[0])
    m4 = finetune_all(model, pre, Xa, Ya)
    score("finetune_all", predict_arrays(m4, pre, Xt)[0])
    m5, _ = adapt_model(m4, pre, Xa, Ya, AdaptConfig(**LINE_ADAPT))
    score("finetune_all_affine", predict_arrays(m5, pre, Xt)[0])
    return row, model


def forward_row(name, ds, Y, cache, epochs, seed):
    """No-adaptation drift correction and σ calibration from the *forward* split inside the
    training range: the same recipe trained on samples before 600 is scored on 600–699; the
    per-joint correction ``true ≈ a + k·pred + d·sign(pred)`` and the σ scale fitted there are
    applied to the model trained on 0–699 when it meets 700–799. Uses no label of 700–799."""
    pre, (lo, hi), over = EXPERIMENTS[name]
    fwd = f"{name}@fwd"
    EXPERIMENTS[fwd] = (pre, (max(0, lo - 100), hi - 100), over)  # the same window, one block earlier
    m_f, _, X, _ = train_or_load(fwd, ds, Y, cache, epochs, seed)
    m, _, _, _ = train_or_load(name, ds, Y, cache, epochs, seed)
    vf, sf = predict_arrays(m_f, pre, X[600:700])
    v, s = predict_arrays(m, pre, X[700:800])
    yb, y = Y[600:700, B], Y[700:800, B]
    row = {"name": name + " +forward", "seed": seed, "epochs": epochs}
    for kind in ("affine", "sign"):
        cols = lambda p: np.stack([np.ones_like(p), p] + ([np.sign(p)] if kind == "sign" else []), 1)
        c = np.linalg.lstsq(cols(vf[:, B]), yb, rcond=None)[0]
        pc = cols(v[:, B]) @ c
        err = np.abs(pc - y)
        row[f"fwd_{kind}_mae_b"] = float(err.mean())
        row[f"fwd_{kind}_coef"] = [float(x) for x in c]
    # σ: scale fitted on the forward residuals, applied to the final model on 700-799
    err_f = np.abs(vf[:, B] - yb)
    scale = float(np.quantile(err_f / sf[:, B], 0.94) / 2)
    err = np.abs(v[:, B] - y)
    row["mae_b"] = float(err.mean())
    row["fwd_sigma_scale"] = scale
    row["fwd_cover1s"] = float(np.mean(err <= scale * s[:, B]))
    row["fwd_cover2s"] = float(np.mean(err <= 2 * scale * s[:, B]))
    # and with the sign correction applied, its σ scale refitted on the corrected forward residuals
    cols = lambda p: np.stack([np.ones_like(p), p, np.sign(p)], 1)
    c = np.linalg.lstsq(cols(vf[:, B]), yb, rcond=None)[0]
    ef = np.abs(cols(vf[:, B]) @ c - yb)
    sc2 = float(np.quantile(ef / sf[:, B], 0.94) / 2)
    e2 = np.abs(cols(v[:, B]) @ c - y)
    row["fwd_sign_cover2s"] = float(np.mean(e2 <= 2 * sc2 * s[:, B]))
    # corrected (affine) predictions with the σ scale of the *uncorrected* forward residuals
    ca = np.linalg.lstsq(np.stack([np.ones_like(vf[:, B]), vf[:, B]], 1), yb, rcond=None)[0]
    pa = ca[0] + ca[1] * v[:, B]
    ea = np.abs(pa - y)
    row["fwd_affine_cover1s"] = float(np.mean(ea <= scale * abs(ca[1]) * s[:, B]))
    row["fwd_affine_cover2s"] = float(np.mean(ea <= 2 * scale * abs(ca[1]) * s[:, B]))
    row["fwd_affine_lt005"] = float(np.mean(ea < 0.05))
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "i2j-cache"),
                    help="preprocessed inputs and trained models (reused: a rerun only scores)")
    ap.add_argument("--only")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--out", default="ccr_experiments.jsonl")
    ap.add_argument("--forward", action="store_true", help="the forward-split correction rows instead")
    a = ap.parse_args()
    torch.set_num_threads(1)  # 2 shared cores: one thread each spins less
    ds = Dataset(a.data)
    Y = ds.labels()
    names = a.only.split(",") if a.only else list(EXPERIMENTS)
    for name in names:
        for seed in [int(s) for s in a.seeds.split(",")]:
            if a.forward:
                row = forward_row(name, ds, Y, Path(a.cache), a.epochs, seed)
            else:
                row, _ = run(name, ds, Y, Path(a.cache), a.epochs, seed)
            print(json.dumps(row), flush=True)
            with open(a.out, "a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
