"""Plot one joint of a recorded run: target, command, sensor readings, estimate ±2σ, truth.

    python scripts/plot_run.py demo.rrd --joint b --out docs/img/demo_b.png

The README's demo figure is drawn this way from the recording `i2j demo` writes.
"""

from __future__ import annotations

import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rig.telemetry import read_recording  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording")
    ap.add_argument("--joint", default="b")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rec = read_recording(args.recording)
    j = args.joint
    fig, ax = plt.subplots(figsize=(10, 4.2), dpi=100)

    def series(path):
        s = rec[path]
        return np.asarray(s.times, float), s.joint(j)

    t, est = series("estimate/q")
    _, sig = series("estimate/sigma")
    ax.fill_between(t, est - 2 * sig, est + 2 * sig, color="tab:blue", alpha=0.2, label="estimate ±2σ")
    ax.plot(t, est, color="tab:blue", lw=1.5, label="estimate (Kalman)")
    ts, qs = series("sensor/q")
    ax.plot(ts, qs, ".", ms=3, color="tab:gray", label="sensor (CNN)")
    for path, style, label in (("target/q", dict(color="k", ls=":", lw=1.2), "target"),
                               ("command/q", dict(color="tab:orange", lw=1.0), "command"),
                               ("truth/q", dict(color="tab:green", lw=1.2), "truth (simulator)")):
        if path in rec:
            tt, v = series(path)
            ax.plot(tt, v, label=label, **style)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"joint {j} (rad)")
    ax.set_title(f"{os.path.basename(args.recording)}: joint {j}" + ("  (truncated recording)" if rec.truncated else ""))
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=8, ncol=6, frameon=False)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out)
    print(args.out)


if __name__ == "__main__":
    main()
