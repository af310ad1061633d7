"""Sim-to-real on the rolling-origin backtest (issue 16, item 4): pre-train on the simulated rig in
the photographs' look, then fine-tune on the newest N photographs before each origin.

    python scripts/sim_transfer.py pretrain --out DIR [--n 4000] [--epochs 30] [--look ccr] [--preset ccr-robust]
    python scripts/sim_transfer.py table DATA --init DIR/sim-ccr.pt [--origins 500,600,700]
        [--n-real 20,50,100] [--variants] [--only WORDS] [--reuse OLD/transfer.json] [--out RESULTS]

``pretrain`` writes ``DIR/sim-ccr`` (``--n`` frames of :func:`rig.sim.look_dataset.simulate_look_dataset`:
look ``ccr``, joint a at 11.065 rad as in photographs 400–800, slack drawn per block of 100,
domain-randomised) and trains ``DIR/sim-ccr.pt`` on it with the ``ccr-plain`` preset's network and
input (``fast`` at 64×48 on the crop x 0.25–1, y 0–0.8; 30 epochs, one thread), its newest 10 %
held out to calibrate σ. ``table`` runs, on the same protocol as ``i2j backtest`` (DATA: the real
photographs, ``i2j dataset import --format ccr``): the 3-NN baseline; the shipped ``sim`` model
and the pre-trained model zero-shot; for each N the ``ccr-plain`` recipe (one network) on the newest N before the origin (labels
de-drifted, σ on forward errors at 4 pseudo-origins min(50, N/2) apart) from scratch and from the
pre-trained weights (``i2j train --init``); and the same recipe on every photograph before the
origin. It prints the table of joint b (MAE, < 0.05 rad, 2σ holds, per origin; the ratios) and
writes it with the figures to RESULTS (``transfer.md``, ``transfer.json``).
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


def pretrain(args) -> None:
    import torch

    from i2j.learn.train import TrainConfig, train
    from rig.dataset import Dataset
    from rig.sim.arm import A_SETPOINTS
    from rig.sim.look_dataset import simulate_look_dataset

    torch.set_num_threads(1)
    out = Path(args.out)
    data = out / f"sim-{args.look}"
    if not (data / "labels.csv").exists():
        s = simulate_look_dataset(data, args.n, look=args.look, seed=args.seed, a_values=(A_SETPOINTS[4],))
        print(f"simulated {s['count']} frames in {s['seconds']} s", file=sys.stderr)
    ds = Dataset(data)
    n = len(ds)
    cut = n - max(1, n // 10)
    cfg = TrainConfig.from_preset(args.preset, joints=list(ds.joints), epochs=args.epochs, seed=args.seed, threads=1)
    t0 = time.time()
    path = out / (f"sim-{args.look}.pt" if args.preset == "ccr-plain" else f"sim-{args.look}-{args.preset}.pt")
    res = train(ds, range(cut), range(cut, n), cfg, path, progress=not args.no_progress)
    print(json.dumps({"checkpoint": str(path), "seconds": round(time.time() - t0, 1),
                      "val_mae": {j: c.get("mae") for j, c in res.calibration.items()}}))


class Fixed:
    """A recipe's reader that is the same checkpoint at every origin (zero-shot)."""

    def __init__(self, path) -> None:
        from i2j.sensor import JointSensor

        self.sensor = JointSensor.load(path)

    def fit(self, ds, train_idx):
        return self.sensor


#: Steps of the ``ccr-plain`` preset on its 100 samples (30 epochs of 3 batches of 32): the
#: ``steps`` variants train a smaller window for as many steps (a window under 64 samples makes
#: one batch an epoch, so 30 epochs are 30 steps).
STEPS = 90


def recipes(init: str, n_real: list[int], workdir: Path, variants: bool = False):
    """The table's rows: zero-shot; per N real-only and sim-pre-trained (the ``ccr-plain`` recipe
    as it is; with ``variants`` also: real-only for :data:`STEPS` steps, and sim-pre-trained at the
    fine-tuning rate throughout — no first stage at 3e-3, which moves every weight by about 0.1
    in 30 Adam steps and so erases the pre-training — as it is and for :data:`STEPS` steps);
    real-only on all before the origin."""
    from i2j.evaluate.backtest import Recipe, preset_recipe

    sim = f"sim-pre-trained ({Path(init).stem})"
    out = [Recipe("shipped sim model, zero-shot", Fixed("sim").fit), Recipe(f"{sim}, zero-shot", Fixed(init).fit)]
    for n in n_real:
        how = {"window": n, "sigma_calib": min(50, n // 2)}
        steps = {"epochs": STEPS // max(1, n // 32)}
        gentle = {"transfer_fraction": 0.0}
        out.append(preset_recipe("ccr-plain", workdir, data=how, label=f"real-only, newest {n}"))
        out.append(preset_recipe("ccr-plain", workdir, init=init, data=how, label=f"{sim} + newest {n}"))
        if variants:
            if steps["epochs"] != 30:
                out.append(preset_recipe("ccr-plain", workdir, data=how, config=steps,
                                         label=f"real-only, newest {n}, {STEPS} steps"))
            out.append(preset_recipe("ccr-plain", workdir, init=init, data=how, config=gentle,
                                     label=f"{sim} + newest {n}, fine-tuning rate"))
            if steps["epochs"] != 30:
                out.append(preset_recipe("ccr-plain", workdir, init=init, data=how, config={**gentle, **steps},
                                         label=f"{sim} + newest {n}, fine-tuning rate, {STEPS} steps"))
    out.append(preset_recipe("ccr-plain", workdir, data={"window": 0}, label="real-only, all before the origin"))
    return out


def _row(res, base, ref, joint="b") -> str:
    from i2j.evaluate.backtest import ratios

    r, rr = ratios(res, base, joint), ratios(res, ref, joint)
    cells = []
    for p, q, q2 in zip(res["origins"], r, rr):
        m = p["joints"][joint]
        cells.append(f"{m['mae']:.3f} / {100 * m['lt_0.05']:.0f} % / {100 * m['cover_2s']:.0f} % / {q:.2f} / {q2:.2f}")
    mm = res["mean"][joint]
    secs = max(p["fit_s"] for p in res["origins"])
    return (f"| {res['recipe']} | " + " | ".join(cells) + f" | {mm['mae']:.3f} | {100 * mm['cover_2s']:.0f} % | "
            f"{max(r):.2f} | {max(rr):.2f} | {secs:.0f} |")


def table(args) -> None:
    import tempfile

    import torch

    from i2j.evaluate.backtest import CachedImages, backtest, baseline
    from i2j.errors import TrainError
    from i2j.evaluate.report import finite
    from rig.dataset import Dataset

    torch.set_num_threads(1)
    ds = CachedImages(Dataset(args.data))
    origins = [int(o) for o in args.origins.split(",")]
    n_real = [int(n) for n in args.n_real.split(",")]
    results, out = [], Path(args.out) if args.out else None
    done = {r["recipe"]: r for r in json.loads(Path(args.reuse).read_text())} if args.reuse else {}
    with tempfile.TemporaryDirectory() as tmp:
        base = backtest(ds, baseline(), origins)
        rows = recipes(args.init, n_real, Path(args.workdir or tmp), args.variants)
        keep = [r for r in rows[:-1] if not args.only or any(w in r.name for w in args.only.split(","))]
        for rec in keep + rows[-1:]:  # the reference (all before the origin) always
            t0 = time.time()
            old = done.get(rec.name)
            if old is not None and [p["origin"] for p in old["origins"]] == origins:
                results.append(old)
                continue
            try:
                results.append(backtest(ds, rec, origins))
            except TrainError as e:  # a diverged training: the row is left out, and says so
                print(f"{rec.name}: left out, {e}", file=sys.stderr)
                continue
            print(f"{rec.name}: b " + " / ".join(f"{p['joints']['b']['mae']:.3f}" for p in results[-1]["origins"])
                  + f" ({time.time() - t0:.0f} s)", file=sys.stderr)
    ref = results[-1]  # real-only on all before the origin
    head = " | ".join(f"{o}: MAE / < 0.05 / 2σ / ÷3-NN / ÷all" for o in origins)
    lines = [f"| recipe (b) | {head} | mean MAE | mean 2σ | worst ÷3-NN | worst ÷all | fit s |",
             "|---" * (len(origins) + 6) + "|", _row(base, base, ref)] + [_row(r, base, ref) for r in results]
    text = "\n".join(lines)
    print(text)
    if out:
        out.mkdir(parents=True, exist_ok=True)
        (out / "transfer.md").write_text(text + "\n")
        keep = [{k: v for k, v in r.items() if k != "origins"} | {"origins": [
            {k: v for k, v in p.items() if k not in ("pred", "sigma")} for p in r["origins"]]} for r in [base] + results]
        (out / "transfer.json").write_text(json.dumps(finite(keep), indent=1))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pretrain")
    p.add_argument("--out", required=True)
    p.add_argument("--n", type=int, default=4000)
    p.add_argument("--look", default="ccr", help="the scene's look (rig.sim.render.LOOKS; default ccr)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="ccr-plain", choices=["ccr-plain", "ccr-robust"],
                   help="the recipe's network and input (default ccr-plain: DIR/sim-LOOK.pt; ccr-robust, with the "
                        "gamma input map, occlusions and exposure changes: DIR/sim-LOOK-ccr-robust.pt)")
    p.add_argument("--no-progress", action="store_true")
    p = sub.add_parser("table")
    p.add_argument("data")
    p.add_argument("--init", required=True)
    p.add_argument("--origins", default="500,600,700")
    p.add_argument("--n-real", default="20,50,100")
    p.add_argument("--out")
    p.add_argument("--workdir")
    p.add_argument("--variants", action="store_true", help="also the steps-matched and fine-tuning-rate rows")
    p.add_argument("--reuse", help="a transfer.json of an earlier run: its rows of the same name and origins are not run again")
    p.add_argument("--only", help="comma list: run only the rows whose name holds one of these (and the reference)")
    args = ap.parse_args(argv)
    pretrain(args) if args.cmd == "pretrain" else table(args)


if __name__ == "__main__":
    main()
