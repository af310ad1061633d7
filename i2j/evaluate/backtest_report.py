"""The backtest's summary and report: one recipe beside the 3-NN baseline, per origin and mean.

``summary(result, base, perturb)`` gives the figures as one JSON-ready dict (rad; shares 0–1);
``markdown(result, base)`` the tables; ``write_report(out, result, base)`` writes

    backtest.json   the summary
    backtest.md     the tables (joints b and a; the perturbed reading where measured)
    backtest.png    MAE per origin of joint b (and a), the recipe beside the baseline

Figures use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from i2j.evaluate.backtest import KEYS, TARGET_COVER, TARGET_RATIO, meets_targets, ratios, table
from i2j.evaluate.report import finite

FILES = ("backtest.json", "backtest.md", "backtest.png")


def _origin_rows(res: dict, base: dict, joint: str) -> list[dict]:
    r = ratios(res, base, joint)
    return [dict({k: p["joints"][joint][k] for k in KEYS}, origin=p["origin"], test=p["test"],
                 baseline_mae=q["joints"][joint]["mae"], ratio=x, fit_s=p["fit_s"] + (p["adapt_s"] or 0),
                 **({"seed_mae": p["seed_mae"][joint]} if "seed_mae" in p else {}))
            for p, q, x in zip(res["origins"], base["origins"], r)]


def _over(m: float, m0: float) -> float:
    """``m / m0``; 1 where both are (near) zero (a joint read exactly clean and perturbed)."""
    if m0 > 1e-9:
        return m / m0
    return 1.0 if m <= 1e-9 else float("inf")


def perturbed_figures(res: dict, joint: str) -> dict:
    """Per perturbation: per origin and mean, MAE, its ratio to the clean MAE, and 2σ coverage."""
    out = {}
    for c in res.get("mean_perturbed", {}):
        per = [{"origin": p["origin"], "mae": p["perturbed"][c][joint]["mae"],
                "ratio_to_clean": _over(p["perturbed"][c][joint]["mae"], p["joints"][joint]["mae"]),
                "cover_2s": p["perturbed"][c][joint]["cover_2s"]} for p in res["origins"]]
        out[c] = {"per_origin": per, "mean": {k: float(np.mean([x[k] for x in per])) for k in
                                               ("mae", "ratio_to_clean", "cover_2s")},
                  "worst_ratio_to_clean": float(max(x["ratio_to_clean"] for x in per)),
                  "least_cover_2s": float(min(x["cover_2s"] for x in per))}
    return out


def summary(res: dict, base: dict, joints: Sequence[str]) -> dict:
    """The figures of ``res`` and the baseline ``base`` (same protocol) per joint, and issue 16's
    unadapted targets on joint b (``targets``; with perturbations, ``robust``: every perturbed MAE ≤
    1.5× the clean one and 2σ holding ≥ 85 % under each, per origin)."""
    out = {"recipe": res["recipe"], "baseline": base["recipe"], "adapt": res["adapt"], "horizon": res["horizon"],
           "origins": [p["origin"] for p in res["origins"]], "joints": {}}
    if "seeds" in res:
        out["seeds"] = list(res["seeds"])
    if "draws" in res:
        out["draws"] = int(res["draws"])  # each perturbed test sample read this many times, pooled
    for j in joints:
        rows = _origin_rows(res, base, j)
        out["joints"][j] = {"per_origin": rows,
                            "mean": dict(res["mean"][j], baseline_mae=base["mean"][j]["mae"],
                                         mean_ratio=float(np.mean([x["ratio"] for x in rows])),
                                         worst_ratio=float(max(x["ratio"] for x in rows))),
                            "baseline_per_origin": [{k: p["joints"][j][k] for k in KEYS} | {"origin": p["origin"]}
                                                    for p in base["origins"]],
                            "baseline_mean": dict(base["mean"][j])}
        if "mean_perturbed" in res:
            out["joints"][j]["perturbed"] = perturbed_figures(res, j)
    if "b" in joints:
        t = meets_targets(res, base, "b")
        t.update(target_ratio=TARGET_RATIO, target_cover=list(TARGET_COVER))
        if "a" in joints:
            t["a_cover_2s_least"] = float(min(p["joints"]["a"]["cover_2s"] for p in res["origins"]))
        if "mean_perturbed" in res:
            pb = out["joints"]["b"]["perturbed"]
            t["robust"] = bool(all(v["worst_ratio_to_clean"] <= 1.5 and v["least_cover_2s"] >= 0.85 for v in pb.values()))
        out["targets"] = t
    return out


def perturbed_table(res: dict, joint: str = "b") -> str:
    """Markdown: per perturbation, MAE per origin (its ratio to the clean MAE), 2σ per origin."""
    per = perturbed_figures(res, joint)
    origins = [p["origin"] for p in res["origins"]]
    lines = [f"| {res['recipe']} ({joint}) | " + " | ".join(f"MAE {o} (× clean)" for o in origins) + " | "
             + " | ".join(f"2σ {o}" for o in origins) + " |", "|---" * (1 + 2 * len(origins)) + "|"]
    clean = " | ".join(f"{p['joints'][joint]['mae']:.3f} (1.00)" for p in res["origins"])
    lines.append(f"| clean | {clean} | " + " | ".join(f"{100 * p['joints'][joint]['cover_2s']:.0f} %"
                                                      for p in res["origins"]) + " |")
    for c, v in per.items():
        maes = " | ".join(f"{x['mae']:.3f} ({x['ratio_to_clean']:.2f})" for x in v["per_origin"])
        covs = " | ".join(f"{100 * x['cover_2s']:.0f} %" for x in v["per_origin"])
        lines.append(f"| {c} | {maes} | {covs} |")
    return "\n".join(lines)


def seed_table(res: dict, base: dict, joint: str = "b") -> str:
    """Markdown: per origin, each seed's MAE and its ratio to the baseline, and their spread."""
    r0 = [q["joints"][joint]["mae"] for q in base["origins"]]
    lines = [f"| {joint}: origin | " + " | ".join(f"seed {s}" for s in res["seeds"]) + " | mean | max − min |",
             "|---" * (len(res["seeds"]) + 3) + "|"]
    for p, m0 in zip(res["origins"], r0):
        maes, mean = p["seed_mae"][joint], p["joints"][joint]["mae"]  # the seeds' mean (over_seeds)
        cells = " | ".join(f"{m:.3f} ({_over(m, m0):.2f})" for m in maes)
        lines.append(f"| {p['origin']} | {cells} | {mean:.3f} ({_over(mean, m0):.2f}) | {max(maes) - min(maes):.3f} |")
    return "\n".join(lines)


def markdown(res: dict, base: dict, joints: Sequence[str], command: str | None = None) -> str:
    parts = [f"# Backtest: {res['recipe']} beside the 3-NN baseline", ""]
    if command:
        parts += ["    " + command, ""]
    for j in joints:
        parts += [table([base, res], base, j), ""]
    if "seeds" in res:
        parts += ["MAE of each seed (its ratio to the baseline's); the tables are their mean:", ""]
        parts += [seed_table(res, base, j) + "\n" for j in joints]
    for j in joints:
        if "mean_perturbed" in res:
            parts += [perturbed_table(res, j), ""]
    return "\n".join(parts)


def plot(path: Path, res: dict, base: dict, joints: Sequence[str]) -> Path:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    origins = [p["origin"] for p in res["origins"]]
    fig, axes = plt.subplots(1, len(joints), figsize=(4.5 * len(joints), 3.4), squeeze=False)
    x = np.arange(len(origins))
    for ax, j in zip(axes[0], joints):
        ax.bar(x - 0.2, [p["joints"][j]["mae"] for p in base["origins"]], 0.4, label=base["recipe"], color="0.6")
        ax.bar(x + 0.2, [p["joints"][j]["mae"] for p in res["origins"]], 0.4, label=res["recipe"], color="C0")
        ax.set_xticks(x, [str(o) for o in origins])
        ax.set_xlabel("origin (next block scored)")
        ax.set_ylabel(f"MAE of {j}, rad")
        ax.set_title(f"joint {j}")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(out, res: dict, base: dict, joints: Sequence[str], command: str | None = None) -> dict:
    """Write :data:`FILES` to the folder ``out``; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = summary(res, base, joints)
    (out / "backtest.json").write_text(json.dumps(finite(s), indent=1))
    (out / "backtest.md").write_text(markdown(res, base, joints, command))
    plot(out / "backtest.png", res, base, joints)
    return s

