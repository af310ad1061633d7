"""The evaluation report: one folder with the paper's tables and figures beside ours.

``write_report(out, summary, sensor, ds, indices, predictions)`` writes, from the summary of
:func:`i2j.evaluate.cli` and the clean/perturbed predictions:

    summary.json          everything measured (rad, rad², s; NaN written as null)
    report.md             the paper's figures beside ours, table by table
    error_histogram.png   signed errors per joint, the paper's 0.05 / 0.15 rad thresholds marked
    thresholds.png        share of |error| below x, the paper's 40 % < 0.05 and 10 % > 0.15 rad marked
    predictions.png       predicted (±2σ) and reference value per sample (the paper's test plot)
    errors.png            error per sample with its max and mean (the paper's error plot)
    calibration.png       share of errors inside kσ against a Gaussian's
    robustness.png        MAE clean and under each perturbation (with/without augmentation if run)
    kfold.png             |error| per fold as box plots, mean and median (with --kfold)
    backbones.png         test MSE per backbone, ours beside the paper's (with --backbones)
    feature_maps.png      outputs of the first convolution block on one input
    learning_curves.png   training loss and validation MAE per epoch, from the checkpoint

Figures use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from i2j.evaluate.evaluation import history_of
from i2j.evaluate.metrics import GT, LT, coverage_curve, error_histogram
from i2j.evaluate.paper import PAPER
from i2j.learn.data import CLEAN

FILES = ("summary.json", "report.md", "error_histogram.png", "thresholds.png", "predictions.png", "errors.png",
         "calibration.png", "robustness.png", "feature_maps.png", "learning_curves.png")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def finite(obj: Any) -> Any:
    """JSON-ready: numpy → Python, non-finite floats → None."""
    if isinstance(obj, dict):
        return {str(k): finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite(obj.tolist())
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _f(x, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:.{digits}g}" if abs(x) >= 1 or x == 0 else f"{x:.{digits}f}"


def _pct(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{100 * x:.1f} %"


# ------------------------------------------------------------------------------------------
# Figures.


def fig_histogram(path: Path, pred: np.ndarray, truth: np.ndarray, joints: Sequence[str]) -> dict:
    plt = _plt()
    J = len(joints)
    fig, axes = plt.subplots(1, J, figsize=(5 * J, 3.6), squeeze=False)
    data = {}
    for j, name in enumerate(joints):
        e = pred[:, j] - truth[:, j]
        a_fin = np.abs(e[np.isfinite(e)])
        lim = max(0.2, float(np.percentile(a_fin, 98))) if a_fin.size else 0.2
        h = error_histogram(e, bins=41, limit=lim)
        data[name] = h
        ax = axes[0, j]
        edges = np.asarray(h["edges"])
        ax.bar(edges[:-1], h["counts"], width=np.diff(edges), align="edge", color="tab:blue", alpha=0.8)
        for t, c in ((LT, "tab:green"), (GT, "tab:red")):
            ax.axvline(t, color=c, ls="--", lw=1)
            ax.axvline(-t, color=c, ls="--", lw=1)
        a = np.abs(e[np.isfinite(e)])
        ax.set_title(f"joint {name}: {100 * np.mean(a < LT):.0f} % < {LT} rad, {100 * np.mean(a > GT):.0f} % > {GT} rad",
                     fontsize=9)
        ax.set_xlabel("prediction error (rad)")
        ax.set_ylabel("samples")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return data


def fig_thresholds(path: Path, pred: np.ndarray, truth: np.ndarray, joints: Sequence[str]) -> None:
    """Cumulative share of |error| below x, with the paper's two points: 40 % < 0.05, 90 % ≤ 0.15 rad."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    top = 0.3
    for j, name in enumerate(joints):
        a = np.sort(np.abs(pred[:, j] - truth[:, j]))
        a = a[np.isfinite(a)]
        if not a.size:
            continue
        top = max(top, min(float(a[-1]), 3.0))
        ax.step(np.r_[0.0, a], np.r_[0.0, np.arange(1, a.size + 1) / a.size], where="post", label=f"joint {name}")
    ax.plot([LT, GT], [0.40, 0.90], "k*", ms=10, label="paper: 40 % < 0.05, 10 % > 0.15 rad")
    for t in (LT, GT):
        ax.axvline(t, color="gray", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlim(1e-3, top)
    ax.set_ylim(0, 1.01)
    ax.set_xlabel("|error| (rad, log)")
    ax.set_ylabel("share of errors below")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_predictions(path: Path, pred, sigma, truth, joints, x=None) -> None:
    plt = _plt()
    J = len(joints)
    n = len(pred)
    x = np.arange(n) if x is None else np.asarray(x)
    fig, axes = plt.subplots(J, 1, figsize=(9, 3 * J), squeeze=False)
    for j, name in enumerate(joints):
        ax = axes[j, 0]
        if sigma is not None:
            ax.fill_between(x, pred[:, j] - 2 * sigma[:, j], pred[:, j] + 2 * sigma[:, j], color="tab:blue",
                            alpha=0.2, lw=0, label="±2σ")
        ax.scatter(x, truth[:, j], s=10, c="tab:red", marker="o", alpha=0.7, label="reference")
        ax.scatter(x, pred[:, j], s=12, c="tab:blue", marker="x", label="predicted")
        ax.set_ylabel(f"{name} (rad)")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("sample")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_errors(path: Path, pred, truth, joints, x=None) -> None:
    plt = _plt()
    J = len(joints)
    x = np.arange(len(pred)) if x is None else np.asarray(x)
    fig, axes = plt.subplots(J, 1, figsize=(9, 2.8 * J), squeeze=False)
    for j, name in enumerate(joints):
        ax = axes[j, 0]
        e = pred[:, j] - truth[:, j]
        a = np.abs(e)
        ax.vlines(x, 0, e, color="tab:red", lw=0.8)
        ax.plot(x, e, "o", ms=2.5, color="tab:red", label="prediction error")
        ax.axhline(np.nanmax(a), color="pink", label=f"max |error| {np.nanmax(a):.3f} rad")
        ax.axhline(np.nanmean(a), color="green", label=f"mean |error| {np.nanmean(a):.3f} rad")
        ax.set_ylabel(f"{name} error (rad)")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("sample")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_calibration(path: Path, pred, sigma, truth, joints) -> dict:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.8, 4))
    ks = np.round(np.arange(0.25, 3.01, 0.25), 2)
    data = {}
    gauss = [math.erf(k / math.sqrt(2)) for k in ks]
    ax.plot(ks, gauss, "k--", label="Gaussian (calibrated)")
    if sigma is not None:
        for j, name in enumerate(joints):
            c = coverage_curve(pred[:, j] - truth[:, j], sigma[:, j], ks)
            data[name] = c
            ax.plot(ks, [r["measured"] for r in c], "o-", ms=3, label=f"joint {name}")
    else:
        ax.text(0.5, 0.5, "the model gives no σ", transform=ax.transAxes, ha="center")
    ax.set_xlabel("k (interval ±kσ)")
    ax.set_ylabel("share of errors inside")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return data


def _robust_rows(s: dict) -> list[tuple[str, float]]:
    rows = [("clean", s["overall"]["mae"])]
    rows += [(c, r["overall"]["mae"]) for c, r in (s.get("perturbed") or {}).items()]
    return rows


def fig_robustness(path: Path, summary: dict) -> None:
    plt = _plt()
    series = [("this model", _robust_rows(summary))]
    aug = summary.get("augmentation")
    if aug:
        series += [("trained without augmentation", _robust_rows(aug["without"])),
                   ("trained with augmentation", _robust_rows(aug["with"]))]
    names = [c for c, _ in series[0][1]]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    w = 0.8 / len(series)
    for k, (label, rows) in enumerate(series):
        d = dict(rows)
        ax.bar(np.arange(len(names)) + k * w - 0.4 + w / 2, [d.get(c, np.nan) for c in names], w, label=label)
    ax.axhline(0.4, color="tab:red", ls="--", lw=1, label="paper: perturbed MAE < 0.4 rad")
    ax.set_xticks(np.arange(len(names)), names, rotation=20, fontsize=8)
    ax.set_ylabel("MAE (rad, all joints)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_kfold(path: Path, kf: dict) -> None:
    plt = _plt()
    errs = [np.abs(np.asarray(e, dtype=float)).reshape(-1) for e in kf["errors"]]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.boxplot(errs, showmeans=True, meanline=True,
               meanprops=dict(color="magenta"), medianprops=dict(color="green"))
    ax.axhspan(*kf.get("paper_mae", (0.03, 0.04)), color="tab:orange", alpha=0.2, label="paper: MAE 0.03–0.04 rad")
    ax.set_xlabel("fold (test block, in time order)")
    ax.set_ylabel("|error| (rad)")
    ax.set_title(f"{kf['k']}-fold cross-validation without shuffling: mean (magenta), median (green)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_backbones(path: Path, bb: dict) -> None:
    plt = _plt()
    rows = bb["rows"]
    names = list(rows)
    ours = [rows[a].get("test_mse", np.nan) if rows[a].get("available") else np.nan for a in names]
    paper = [rows[a].get("paper_test_mse") or np.nan for a in names]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    x = np.arange(len(names))
    ax.bar(x - 0.2, paper, 0.4, label="paper", color="tab:gray")
    ax.bar(x + 0.2, ours, 0.4, label="ours (this data)", color="tab:blue")
    for i, a in enumerate(names):
        if not rows[a].get("available"):
            ax.text(x[i] + 0.2, 0, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_yscale("log")
    ax.set_xticks(x, names, rotation=20, fontsize=8)
    ax.set_ylabel("test MSE (rad², log)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def first_block_maps(model, x):
    """Output ``[C, h, w]`` of the first convolution block of ``model`` on one input ``x [1,3,H,W]``.

    The first block is the run of ReLUs at the first ReLU's resolution (VGG-16: conv1_1, conv1_2
    before the first pool; ``fast``: its first stage); we take the last of them.
    """
    import torch
    from torch import nn

    outs: list = []
    hooks = [m.register_forward_hook(lambda _m, _i, o: outs.append(o.detach().clone()))
             for m in model.modules() if isinstance(m, (nn.ReLU, nn.ReLU6, nn.SiLU))]
    try:
        with torch.inference_mode():
            model(x)
    finally:
        for h in hooks:
            h.remove()
    outs = [o for o in outs if o.ndim == 4]
    if not outs:
        raise ValueError("the model has no convolution block with a ReLU to show")
    first = outs[0].shape[-2:]
    block = [o for o in outs if o.shape[-2:] == first]
    return block[-1][0].float().numpy()


def fig_feature_maps(path: Path, sensor, image: np.ndarray, max_maps: int = 32) -> dict:
    plt = _plt()
    # the network as a torch module (its layers' outputs): loaded from the checkpoint where ONNX Runtime serves
    model = sensor.torch_model() if hasattr(sensor, "torch_model") else getattr(sensor, "model", None)
    pre = getattr(sensor, "preprocess", None)
    if model is None or pre is None:
        raise ValueError("the sensor exposes no .model / .preprocess to take feature maps from")
    inp = pre.batch_uint8([image])
    maps = first_block_maps(model.eval(), pre.tensor(inp))
    C = maps.shape[0]
    # the most active channels: the informative ones
    order = np.argsort(-maps.reshape(C, -1).std(1))[: max_maps]
    n = len(order) + 1
    cols = min(8, n)
    rows = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(1.6 * cols, 1.4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    shown = inp[0] if getattr(pre, "color", "rgb") == "rgb" else inp[0][:, :, ::-1]
    axes[0, 0].imshow(shown)
    axes[0, 0].set_title("input", fontsize=7)
    for k, c in enumerate(order, start=1):
        ax = axes.ravel()[k]
        ax.imshow(maps[c], cmap="viridis")
        ax.set_title(f"ch {c}", fontsize=6)
    fig.suptitle(f"first convolution block: {len(order)} of {C} channels ({maps.shape[2]}×{maps.shape[1]})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"channels": int(C), "shown": [int(c) for c in order], "size": [int(maps.shape[2]), int(maps.shape[1])]}


def fig_learning_curves(path: Path, history: list[dict]) -> bool:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.6))
    if not history:
        ax.text(0.5, 0.5, "the checkpoint carries no training history", transform=ax.transAxes, ha="center")
        ax.axis("off")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return False
    ep = np.array([h.get("epoch", i + 1) for i, h in enumerate(history)], dtype=float)
    tl = np.array([h.get("train_loss", np.nan) for h in history], dtype=float)
    ax.plot(ep, tl, "-", color="tab:blue", label="train loss (MSE, normalised labels)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("train loss")
    vm = np.array([h.get("val_mae", np.nan) for h in history], dtype=float)
    handles, labels = ax.get_legend_handles_labels()
    if np.isfinite(vm).any():
        ax2 = ax.twinx()
        ax2.plot(ep, vm, "-", color="tab:orange", label="validation MAE (rad)")
        ax2.set_ylabel("validation MAE (rad)")
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    stages = [h.get("stage") for h in history]
    trans = ax.get_xaxis_transform()  # x in data, y in axes fraction
    if stages:
        ax.text(ep[0], 0.97, f" {stages[0]}", transform=trans, fontsize=7, va="top", color="gray")
    for i in range(1, len(stages)):
        if stages[i] != stages[i - 1]:
            ax.axvline(ep[i] - 0.5, color="gray", ls=":", lw=1)
            ax.text(ep[i] - 0.5, 0.97, f" {stages[i]}", transform=trans, fontsize=7, va="top", color="gray")
    fig.legend(handles, labels, fontsize=7, loc="lower center", ncol=2, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------------------
# Markdown.


def _metrics_table(summary: dict, joints: Sequence[str]) -> list[str]:
    L = ["| | MSE (rad²) | MAE (rad) | max (rad) | < 0.05 rad | > 0.15 rad | inside 1σ | inside 2σ |",
         "|---|---|---|---|---|---|---|---|",
         f"| paper (one joint, its test set) | ≈ {PAPER_REF['test_mse']} | – | – | ≈ {_pct(PAPER_REF['lt_0.05'])} | "
         f"≈ {_pct(PAPER_REF['gt_0.15'])} | – | – |"]
    for j in joints:
        m = summary["joints"][j]
        L.append(f"| ours, joint `{j}` | {_f(m['mse'])} | {_f(m['mae'])} | {_f(m['max'])} | {_pct(m['lt_0.05'])} | "
                 f"{_pct(m['gt_0.15'])} | {_pct(m['cover_1s'])} | {_pct(m['cover_2s'])} |")
    if len(joints) > 1:
        m = summary["overall"]
        L.append(f"| ours, all joints pooled | {_f(m['mse'])} | {_f(m['mae'])} | {_f(m['max'])} | {_pct(m['lt_0.05'])} | "
                 f"{_pct(m['gt_0.15'])} | {_pct(m['cover_1s'])} | {_pct(m['cover_2s'])} |")
    return L


def _robust_table(series: list[tuple[str, dict]], joints: Sequence[str]) -> list[str]:
    conds = ["clean"] + list(series[0][1].get("perturbed") or {})
    head = "| condition | " + " | ".join(f"{label}: MAE (rad)" for label, _ in series) + " |"
    L = [head, "|---|" + "---|" * len(series)]
    for c in conds:
        cells = []
        for _, s in series:
            r = s if c == "clean" else (s.get("perturbed") or {}).get(c)
            if r is None:
                cells.append("–")
                continue
            per = ", ".join(f"{j} {_f(r['joints'][j]['mae'])}" for j in joints) if len(joints) > 1 else ""
            cells.append(f"{_f(r['overall']['mae'])}" + (f" ({per})" if per else ""))
        L.append(f"| {c} | " + " | ".join(cells) + " |")
    return L


PAPER_REF: dict = {}


def write_markdown(path: Path, summary: dict, files: dict, history_len: int) -> None:
    """``report.md``: the evaluation's figures section by section, the paper's beside them where it
    has them (``summary``: the evaluation's summary; ``files``: the report's figure files)."""
    PAPER_REF.update(PAPER)
    joints = list(summary["joints"])
    L = _md_accuracy(summary, joints)
    if summary.get("perturbed"):
        L += _md_robustness(summary, joints)
    if summary.get("kfold"):
        L += _md_kfold(summary["kfold"], joints)
    if summary.get("backbones"):
        L += _md_backbones(summary["backbones"], joints, files)
    L.append("## Feature maps of the first convolution block")
    L.append("")
    fm = files.get("feature_maps.png")
    L.append("![feature maps](feature_maps.png)" if fm else "(not available for this model)")
    L.append("")
    L.append("## Learning curves (from the checkpoint's history)")
    L.append("")
    L.append("![learning curves](learning_curves.png)" if history_len else
             "The checkpoint carries no training history.")
    L.append("")
    L.append("All figures: `summary.json`.")
    path.write_text("\n".join(L) + "\n")


def _md_accuracy(summary: dict, joints: list[str]) -> list[str]:
    """The report's head: what was scored, the accuracy table, the figures of the errors and of σ."""
    L: list[str] = []
    L.append(f"# Evaluation of `{summary.get('model')}` ({summary.get('arch')})")
    L.append("")
    rng = summary.get("range")
    L.append(f"Data set `{summary.get('data')}`, {summary['count']} samples"
             f"{f' ({rng[0]}:{rng[1]})' if rng else ''}, joints {', '.join(joints)}; scored against the "
             f"{'labels (commanded values, as the paper)' if summary.get('truth') == 'label' else 'true values'}. "
             "Angles in rad. The paper's figures are for its own rig and test split, one joint.")
    L.append("")
    L.append("## Accuracy and thresholds (the paper's test-set figures)")
    L.append("")
    L += _metrics_table(summary, joints)
    L.append("")
    if summary.get("ms_per_image") is not None:
        L.append(f"Prediction time here: {summary['ms_per_image']:.1f} ms per image (batched, this machine's CPU); "
                 f"the paper: {PAPER['seconds_per_image']} s per image on an RTX 3060.")
        L.append("")
    for name, png in (("error histogram", "error_histogram"), ("thresholds", "thresholds"),
                      ("predictions", "predictions"), ("errors", "errors")):
        L.append(f"![{name}]({png}.png)")
        L.append("")
    L.append("## Uncertainty (not in the paper)")
    L.append("")
    L.append("Share of errors inside ±kσ; a calibrated σ follows the dashed Gaussian line (68 % at 1σ, 95 % at 2σ).")
    L.append("")
    L.append("![calibration](calibration.png)")
    L.append("")
    return L


def _md_robustness(summary: dict, joints: list[str]) -> list[str]:
    """The robustness section: MAE under each perturbation (with the augmentation comparison)."""
    L = ["## Robustness (the paper: every perturbed MAE < 0.4 rad)", ""]
    series = [("this model", summary)]
    aug = summary.get("augmentation")
    if aug:
        series += [("trained without augmentation", aug["without"]), ("trained with augmentation", aug["with"])]
    L += _robust_table(series, joints)
    L.append("")
    if aug:
        L.append(f"The two comparison models were trained on samples {aug['train'][0]}:{aug['train'][1]} "
                 f"with the same recipe, {aug['with'].get('augment') and len(aug['with']['augment'])} perturbations "
                 f"as augmentation or none, and tested on {aug['test'][0]}:{aug['test'][1]}.")
        L.append("")
    L.append("![robustness](robustness.png)")
    L.append("")
    return L


def _md_kfold(kf: dict, joints: list[str]) -> list[str]:
    """The k-fold section: one row per fold, then all folds together (mean ± std)."""
    L = [f"## {kf['k']}-fold cross-validation without shuffling (the paper: MAE 0.03–0.04 rad per fold)", ""]
    multi = len(joints) > 1
    per_head = "".join(f" MAE `{j}` |" for j in joints) if multi else ""
    L.append(f"| fold | test samples | MAE (rad) |{per_head} MSE (rad²) | < 0.05 rad | > 0.15 rad | inside 2σ |")
    L.append("|---|---|---|" + ("---|" * len(joints) if multi else "") + "---|---|---|---|")
    for r in kf["folds"]:
        m = r["overall"]
        per = "".join(f" {_f(r['joints'][j]['mae'])} |" for j in joints) if multi else ""
        L.append(f"| {r['fold'] + 1} | {r['test'][0]}:{r['test'][1]} | {_f(m['mae'])} |{per} {_f(m['mse'])} | "
                 f"{_pct(m['lt_0.05'])} | {_pct(m['gt_0.15'])} | {_pct(m['cover_2s'])} |")
    per_all = ""
    if multi:
        for j in joints:
            a = np.array([r["joints"][j]["mae"] for r in kf["folds"]], dtype=float)
            per_all += f" {_f(float(a.mean()))} ± {_f(float(a.std()))} |"
    L.append(f"| all | | {_f(kf['mae']['mean'])} ± {_f(kf['mae']['std'])} (range {_f(kf['mae']['min'])}–"
             f"{_f(kf['mae']['max'])}) |{per_all} {_f(kf['mse']['mean'])} | | | |")
    if multi:
        L.append("")
        L.append("MAE and the shares pool every joint's errors; the per-joint columns are each joint's MAE.")
    L.append("")
    r0, r1 = kf.get("range") or (kf["folds"][0]["test"][0], kf["folds"][-1]["test"][1])
    L.append(f"Samples {r0}:{r1} in {kf['k']} contiguous folds. Each fold trains a fresh model "
             f"({kf['config'].get('arch')}, {kf['config'].get('epochs')} epochs) on the other {kf['k'] - 2} folds, "
             "validates on the fold before the test fold in time (σ is calibrated there), and tests on its "
             "fold: the paper's 8:1:1 at k = 10.")
    L.append("")
    L.append("![k-fold](kfold.png)")
    L.append("")
    return L


def _md_backbones(bb: dict, joints: list[str], files: dict) -> list[str]:
    """The backbones section: test MSE and MAE of each comparison backbone beside the paper's."""
    L = ["## Backbones (test MSE, rad²)", ""]
    L.append(f"Each trained on samples {bb['train'][0]}:{bb['train'][1]}, tested on {bb['test'][0]}:{bb['test'][1]}; "
             "MSE and MAE pool every joint (per joint in brackets); the paper's MSE is of its one joint.")
    L.append("")
    L.append("| backbone | paper | ours: MSE | ours: MAE (rad) | epochs | ms / image | note |")
    L.append("|---|---|---|---|---|---|---|")
    for a, r in bb["rows"].items():
        if r.get("available"):
            per = ""
            if len(joints) > 1 and r.get("joints"):
                per = " (" + ", ".join(f"{j} {_f(r['joints'][j]['mae'])}" for j in joints) + ")"
            L.append(f"| {a} | {_f(r.get('paper_test_mse'))} | {_f(r['test_mse'])} | {_f(r['test_mae'])}{per} | "
                     f"{r.get('epochs')} | {_f(r.get('ms_per_image'), 3)} | "
                     f"{'ImageNet weights' if r.get('pretrained') else 'from random weights'} |")
        else:
            msg = str(r.get("error", "not available")).replace("|", "/")
            L.append(f"| {a} | {_f(r.get('paper_test_mse'))} | not run | – | – | – | {msg} |")
    L.append("")
    if "backbones.png" in files:
        L.append("![backbones](backbones.png)")
        L.append("")
    return L


def write_report(out: str | Path, summary: dict, sensor, ds, indices: Sequence[int],
                 predictions: dict | None) -> dict[str, str]:
    """Write every file of the report into ``out`` (created); return ``{file: what it shows}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    joints = list(summary["joints"])
    files: dict[str, str] = {}
    if predictions is None:
        raise ValueError("write_report needs the predictions (evaluate(..., keep_predictions=True))")
    p = predictions[CLEAN]
    pred, sigma, truth = p["pred"], p["sigma"], p["truth"]
    x = np.asarray(list(indices))
    summary["histogram"] = fig_histogram(out / "error_histogram.png", pred, truth, joints)
    files["error_histogram.png"] = "signed errors per joint with the 0.05 / 0.15 rad thresholds"
    fig_thresholds(out / "thresholds.png", pred, truth, joints)
    files["thresholds.png"] = "cumulative share of |error| with the paper's two thresholds"
    fig_predictions(out / "predictions.png", pred, sigma, truth, joints, x)
    files["predictions.png"] = "predicted (±2σ) and reference value per sample"
    fig_errors(out / "errors.png", pred, truth, joints, x)
    files["errors.png"] = "error per sample, its max and mean"
    summary["calibration"] = fig_calibration(out / "calibration.png", pred, sigma, truth, joints)
    files["calibration.png"] = "share of errors inside ±kσ against a Gaussian's"
    if summary.get("perturbed"):
        fig_robustness(out / "robustness.png", summary)
        files["robustness.png"] = "MAE clean and under each perturbation"
    if summary.get("kfold"):
        fig_kfold(out / "kfold.png", summary["kfold"])
        files["kfold.png"] = "|error| per fold"
    if summary.get("backbones"):
        fig_backbones(out / "backbones.png", summary["backbones"])
        files["backbones.png"] = "test MSE per backbone, ours and the paper's"
    try:
        summary["feature_maps"] = fig_feature_maps(out / "feature_maps.png", sensor, ds.image(int(x[0])))
        files["feature_maps.png"] = "first convolution block's outputs on the first evaluated image"
    except ValueError as e:
        summary["feature_maps"] = {"error": str(e)}
    hist = history_of(sensor)
    fig_learning_curves(out / "learning_curves.png", hist)
    files["learning_curves.png"] = "training loss and validation MAE per epoch" if hist else "no history in the checkpoint"
    files["summary.json"] = "every figure measured"
    files["report.md"] = "the paper's tables and figures beside ours"
    write_markdown(out / "report.md", summary, files, len(hist))
    summary["files"] = files
    (out / "summary.json").write_text(json.dumps(finite(summary), indent=1) + "\n")
    return files
