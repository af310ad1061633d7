"""Record the figures a restructuring must leave unchanged, and compare two records.

    python scripts/proof_of_no_change.py record OUT_DIR [--ccr ../shared/data/ccr-real]
    python scripts/proof_of_no_change.py compare BEFORE_DIR AFTER_DIR [--noise BEFORE2_DIR]

``record`` runs, through the command line as a user would: ``i2j bench loop --json`` (per-target
final joints), ``i2j bench filter --json``, ``i2j calibrate --rig sim --model sim --json``,
``i2j demo`` then ``i2j replay demo.rrd --json`` (recorded readings and the network re-run), and
the shipped models' readings (value and σ per joint, the plain network on one thread) on a fixed
set of frames: 24 simulated frames (seed 7) and every 40th real photograph. Every model is loaded plain (not traced) so that the record repeats. ``compare`` prints, per figure, whether it is
bit-identical, and the difference where it is not. Figures that move between two records of
the same code (``--noise``: a second "before" record) are run-to-run variation — wall-clock
timings, and what the wall clock feeds (the calibration's measured vision latency) — and are
listed apart with the largest relative change seen; every other figure must be identical.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

def _toml(path: Path) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    d = tomllib.loads(path.read_text())
    d.get("calibration", {}).pop("created", None)  # a time stamp
    return d


#: Runs the command line with every JointSensor plain (its trace at load turned off): whether the traced
#: form is kept is decided by a timing race at load, and the two forms read 1e-7 rad apart.
_PLAIN_CLI = """
import sys
from i2j.sensor import JointSensor
JointSensor._try_trace = lambda self: None
from i2j.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _i2j(*args: str, cwd: str) -> dict:
    r = subprocess.run([sys.executable, "-c", _PLAIN_CLI, *args], capture_output=True, text=True, cwd=cwd)
    if r.returncode not in (0, 1):
        raise SystemExit(f"i2j {' '.join(args)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1]) | {"_exit": r.returncode}


def _sensor_class():
    try:
        from i2j import JointSensor  # the face the restructuring adds
    except ImportError:
        from i2j.sensor import JointSensor
    return JointSensor


def _readings(out: Path, ccr: Path | None) -> dict:
    import cv2
    import numpy as np

    frames = {"sim": _render_sim(24, 7)}
    if ccr is not None and (ccr / "labels.csv").exists():
        files = sorted((ccr / "imgs").iterdir(), key=lambda f: int(f.stem))
        frames["real"] = [cv2.imread(str(f)) for f in files[::40]]
    import torch

    torch.set_num_threads(1)
    JS = _sensor_class()
    res = {}
    for model in ("sim", "ccr-real"):
        try:  # the torch engine, the plain network: the reference every engine is compared with
            s = JS.load(model, engine="torch")
        except TypeError:  # a tree from before the engines
            try:
                s = JS.load(model, engine="torch")  # since issue 17: no trace at load
            except TypeError:
                s = JS.load(model, fast=False)
        for name, imgs in frames.items():
            v, sg = s.predict(imgs)
            res[f"{model}/{name}"] = {"values": np.asarray(v).tolist(), "sigma": np.asarray(sg).tolist()}
    return res


def _render_sim(n: int, seed: int) -> list:
    """``n`` frames of the simulated arm at random joints of the built-in rig's range, half of
    them domain-randomised; the same ``seed`` gives the same frames."""
    import numpy as np
    from rig.sim.render import render

    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        q = {"a": float(rng.uniform(9.4, 11.2)), "b": float(rng.uniform(-5.24, 5.24))}
        out.append(render(q, 480, 330, randomize=bool(k % 2), rng=rng, noise=2.0))
    return out


def record(out_dir: str, ccr: str | None) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="i2j-proof-") as tmp:
        figures = {
            "bench_loop": _i2j("bench", "loop", "--json", cwd=tmp),
            "bench_filter": _i2j("bench", "filter", "--json", cwd=tmp),
            "calibrate_sim": _i2j("calibrate", "--rig", "sim", "--model", "sim", "--out", "CALIB.toml", "--json", cwd=tmp),
        }
        figures["demo"] = _i2j("demo", "--json", cwd=tmp)
        figures["replay"] = _i2j("replay", "demo.rrd", "--json", cwd=tmp)
        figures["replay_model"] = _i2j("replay", "demo.rrd", "--model", "sim", "--json", cwd=tmp)
        figures["calib_file"] = _toml(Path(tmp, "CALIB.toml"))
    figures["readings"] = _readings(out, Path(ccr) if ccr else None)
    (out / "figures.json").write_text(json.dumps(figures, indent=1, sort_keys=True))
    print(f"wrote {out / 'figures.json'}")


def _walk(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                yield path + "/" + k, "only in " + ("after" if k not in a else "before"), None
            else:
                yield from _walk(a[k], b[k], path + "/" + k)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            yield from _walk(x, y, f"{path}[{i}]")
    elif a != b and not (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
        d = abs(a - b) if isinstance(a, (int, float)) and isinstance(b, (int, float)) else None
        yield path, f"{a!r} -> {b!r}", d


def _rel(a, b) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def compare(before: str, after: str, noise: str | None = None) -> int:
    a = json.loads(Path(before, "figures.json").read_text())
    b = json.loads(Path(after, "figures.json").read_text())
    moving = {}
    if noise:
        for path, _, d in _walk(a, json.loads(Path(noise, "figures.json").read_text())):
            moving[path] = d
    total = sum(1 for _ in _leaves(a))
    changed, varied = [], []
    for path, what, d in _walk(a, b):
        (varied if path in moving else changed).append((path, what, d))
    for path, what, d in varied:
        print(f"run-to-run  {path}: {what}")
    for path, what, d in changed:
        print(f"CHANGED     {path}: {what}")
    print(f"{total} figures: {total - len(varied) - len(changed)} identical, {len(varied)} moved as they move "
          f"between two records of the same code, {len(changed)} changed otherwise")
    return 1 if changed else 0


def _leaves(x):
    if isinstance(x, dict):
        for v in x.values():
            yield from _leaves(v)
    elif isinstance(x, list):
        for v in x:
            yield from _leaves(v)
    else:
        yield x


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "record":
        ccr = sys.argv[sys.argv.index("--ccr") + 1] if "--ccr" in sys.argv else os.environ.get("I2J_CCR_REAL")
        record(sys.argv[2], ccr)
    elif len(sys.argv) in (4, 6) and sys.argv[1] == "compare":
        sys.exit(compare(sys.argv[2], sys.argv[3], sys.argv[5] if len(sys.argv) == 6 else None))
    else:
        sys.exit(__doc__)
