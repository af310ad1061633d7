"""Exploration on the rolling-origin backtest (i2j.backtest): recipes by name, results as JSON.

    python scripts/backtest_experiments.py DATA RECIPE [RECIPE ...] [--origins 500,600,700]
        [--adapt 20] [--out DIR] [--workdir DIR]

DATA: an i2j data set of the real photographs (``i2j dataset import --format ccr``). Each recipe's
result goes to ``OUT/<recipe>[-adapt N].json`` (figures only) and its table, beside the 3-NN
baseline on the same protocol, to stdout. ``list`` prints the recipe names. Trainings use one
torch thread. The recipe variants the library does not hold are in scripts/backtest_variants.py.
The chosen recipe's table (docs/journal/backtest.md):

    python scripts/backtest_experiments.py DATA knn-dd5 --origins 500,600,700
    python scripts/backtest_experiments.py DATA knn-dd5-shift --origins 500,600,700,720 --adapt 20
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from i2j.evaluate.backtest import CachedImages, Recipe, backtest, baseline, knn_recipe, table  # noqa: E402
from i2j.sensor.knn import KnnFeatures  # noqa: E402
from backtest_variants import cnn_recipe, dedrift_recipe, level_recipe, mean_recipe, summary_table  # noqa: E402


def shipped_config(**over):
    """The ccr-real flags shipped with version 0.1.0 (half-life 150 over all, the forward block's
    side offsets), trained on the photos before the origin."""
    from i2j.learn.train import TrainConfig
    from i2j.sensor.models import default_preprocess
    from i2j.sensor.preprocess import Preprocess

    base = default_preprocess("fast").to_dict()
    base.update(width=64, height=48, crop=[0.25, 0.0, 1.0, 0.8])
    kw = dict(recency_halflife=150.0, augment=[], jitter=0.0, epochs=30, forward_block=100,
              forward_correction="sides", threads=1, seed=0, input=Preprocess.from_dict(base).to_dict())
    kw.update(over)
    return TrainConfig.from_preset("default", **kw)


def recipes(workdir: Path) -> dict[str, Recipe]:
    cnn = cnn_recipe(shipped_config(forward_block=0), name="fast hl150", workdir=workdir)
    knnl = knn_recipe(level=6, name="3-NN level 6")
    knndd = knn_recipe(dedrift=5, calib=50, history=4, name="3-NN de-drifted 5")
    cnndd = dedrift_recipe(cnn_recipe(shipped_config(forward_block=0, recency_halflife=None),
                                      name="fast dd5 w100", workdir=workdir), window=100)
    r = {
        "knn3-w100": baseline(),
        "knn-dd5": knndd,
        "knn-dd5-shift": knn_recipe(dedrift=5, calib=50, history=4, shift=True, name="3-NN de-drifted 5, shift adapt"),
        "cnn-dd5-w300": dedrift_recipe(cnn_recipe(shipped_config(forward_block=0, recency_halflife=None),
                                                  name="fast dd5 w300", workdir=workdir), window=300),
        "cnn-dd5-w300-hl100": dedrift_recipe(cnn_recipe(shipped_config(forward_block=0, recency_halflife=100.0),
                                                        name="fast dd5 w300 hl100", workdir=workdir), window=300),
        "cnn-dd5-w100": cnndd,
        "mean-knndd5-cnndd5w100": mean_recipe([knndd, cnndd], name="mean of 3-NN dd5 and fast dd5 w100"),
        "knn-level6": knnl,
        "cnn-hl150": cnn,
        "cnn-hl150-level20": level_recipe(cnn, 20),
        "mean-cnn-knnlevel6": mean_recipe([cnn, knnl]),
        "mean-cnnlevel20-knnlevel6": mean_recipe([level_recipe(cnn, 20), knnl]),
        "knn3-w50": knn_recipe(window=50, name="3-NN over newest 50"),
        "knn3-w75": knn_recipe(window=75, name="3-NN over newest 75"),
        "knn3inv-w75": knn_recipe(window=75, weighting="inverse", name="3-NN (1/d) over newest 75"),
        "knn-grad-w75": knn_recipe(window=75, spec=KnnFeatures(kind="grad"), name="3-NN gradients, newest 75"),
        "shipped": cnn_recipe(shipped_config(), name="shipped ccr-real recipe", workdir=workdir),
    }
    return r


def strip(res: dict) -> dict:
    """A backtest result without its prediction arrays (JSON)."""
    out = dict(res)
    out["origins"] = [{k: v for k, v in p.items() if k not in ("pred", "sigma")} for p in res["origins"]]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("recipe", nargs="+")
    ap.add_argument("--origins", default="500,600,700")
    ap.add_argument("--adapt", type=int, default=0)
    ap.add_argument("--out", default="backtest-results")
    ap.add_argument("--workdir", default=None, help="where CNN checkpoints go (default OUT/ckpt)")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from rig.dataset import Dataset

    out = Path(a.out)
    work = Path(a.workdir) if a.workdir else out / "ckpt"
    work.mkdir(parents=True, exist_ok=True)
    reg = recipes(work)
    if a.recipe == ["list"]:
        print("\n".join(f"{k}: {v.name}" for k, v in reg.items()))
        return 0
    bad = [r for r in a.recipe if r not in reg]
    if bad:
        print(f"unknown recipe(s) {bad}: 'list' names them", file=sys.stderr)
        return 2
    ds = CachedImages(Dataset(a.data))
    origins = [int(o) for o in a.origins.split(",")]
    base = backtest(ds, baseline(), origins, adapt=a.adapt)
    results = []
    for key in a.recipe:
        t0 = time.time()
        res = backtest(ds, reg[key], origins, adapt=a.adapt)
        res["wall_s"] = time.time() - t0
        results.append(res)
        tag = key + (f"-adapt{a.adapt}" if a.adapt else "")
        (out / f"{tag}.json").write_text(json.dumps(strip(res), indent=1))
        np.savez(out / f"{tag}.npz", **{f"pred{p['origin']}": p["pred"] for p in res["origins"]},
                 **{f"sigma{p['origin']}": p["sigma"] for p in res["origins"] if p["sigma"] is not None})
        print(f"{key}: {res['wall_s']:.0f} s", file=sys.stderr, flush=True)
    for j in ("b", "a"):
        print(summary_table([base] + results, base, j))
        print()
        print(table([base] + results, base, j))
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
