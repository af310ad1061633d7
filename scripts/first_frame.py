"""Time to first frame of the commands that only run a model: ``demo``, ``servo``, ``replay``, ``evaluate``.

    python scripts/first_frame.py [--repeats 3] [--model sim] [--engine auto|onnx|torch] [--cold]

Each command runs as a user runs it (``python -m i2j ...``, a fresh process), with the sensor's
``predict_prepared`` wrapped to note the wall-clock time when its first batch is read and then
end the process; the figure is that time less the time the process was started (so the
interpreter's own start is counted). Also noted: the process's CPU time by then (user + system,
all its threads: less hostage to a busy machine than the wall time), whether torch was imported by
then, and the engine. A first run makes what is missing (a demo recording for ``replay``, a small simulated data
set for ``evaluate``, the model's cached exported form, the gain design) and is not counted. The
processes share one fresh cache folder (``$I2J_CACHE_DIR`` in the run's temporary folder): a warm
start finds the exported network and the gain design there; with ``--cold`` the gain designs
(``design-*.json``) are removed before each counted run, so every start designs with
python-control (the exported network is kept). Prints one JSON object: per command the medians
(wall and CPU) and each run (s), with the load average before each run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WRAPPER = """
import os, sys, time
from i2j.sensor import joint_sensor as js
_orig = js.JointSensor.predict_prepared
def _first(self, b):
    out = _orig(self, b)
    sys.stderr.write(f"I2J_FIRST_FRAME {time.time()!r} {'torch' in sys.modules} {self.engine}\\n")
    sys.stderr.flush()
    os._exit(0)
js.JointSensor.predict_prepared = _first
if os.environ.get("I2J_FIRST_FRAME_ENGINE"):
    _load = js.JointSensor.load.__func__
    js.JointSensor.load = classmethod(lambda cls, *a, **k: _load(cls, *a, **{**k, "engine": os.environ["I2J_FIRST_FRAME_ENGINE"]}))
from i2j.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _env(engine: str | None, cache: Path | None = None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if cache is not None:
        env["I2J_CACHE_DIR"] = str(cache)
    if engine and engine != "auto":
        env["I2J_FIRST_FRAME_ENGINE"] = engine
    return env


def first_frame(argv: list[str], cwd: str, engine: str | None = None, cache: Path | None = None) -> dict:
    """One fresh process of ``i2j argv``: seconds from its start to its first frame read."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.time()
    r = subprocess.run([sys.executable, "-c", WRAPPER, *argv], capture_output=True, text=True, cwd=cwd,
                       env=_env(engine, cache), timeout=600)
    for line in r.stderr.splitlines():
        if line.startswith("I2J_FIRST_FRAME "):
            _, t, torch_loaded, eng = line.split()
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            return {"s": float(t) - t0, "cpu_s": round(cpu, 3), "torch_imported": torch_loaded == "True",
                    "engine": eng}
    raise SystemExit(f"i2j {' '.join(argv)} read no frame (exit {r.returncode}):\n{r.stderr[-2000:]}")


def _prepare(tmp: Path, model: str) -> dict[str, list[str]]:
    run = lambda *a: subprocess.run([sys.executable, "-m", "i2j", *a], cwd=tmp, env=_env(None, tmp / "cache"),  # noqa: E731
                                    capture_output=True, text=True, check=True)
    run("demo", "--model", model, "--record", str(tmp / "demo.rrd"), "--json")
    run("dataset", "simulate", "--out", str(tmp / "data"), "--n", "64", "--seed", "3", "--json")
    return {"demo": ["demo", "--model", model, "--record", str(tmp / "run.rrd")],
            "servo": ["servo", "--rig", "sim", "--model", model, "--target", "b=-1.0"],
            "replay": ["replay", str(tmp / "demo.rrd"), "--model", model],
            "evaluate": ["evaluate", "--model", model, "--data", str(tmp / "data"), "--json"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--model", default="sim")
    ap.add_argument("--engine", default="auto", choices=["auto", "onnx", "torch"])
    ap.add_argument("--only", help="comma list of commands (default: all four)")
    ap.add_argument("--cold", action="store_true", help="remove the cached gain designs before each counted run")
    a = ap.parse_args()
    out: dict = {"model": a.model, "engine_asked": a.engine, "cpus": len(os.sched_getaffinity(0)),
                 "design_cache": "cold" if a.cold else "warm"}
    with tempfile.TemporaryDirectory(prefix="i2j-first-frame-") as tmp:
        cache = Path(tmp) / "cache"
        cmds = _prepare(Path(tmp), a.model)
        if a.only:
            cmds = {k: v for k, v in cmds.items() if k in a.only.split(",")}
        for name, argv in cmds.items():
            first_frame(argv, tmp, a.engine, cache)  # warm-up: the OS's file cache, a missing export
            runs = []
            for _ in range(a.repeats):
                for f in cache.glob("design-*.json") if a.cold else ():
                    f.unlink()
                load = os.getloadavg()[0]
                runs.append(dict(first_frame(argv, tmp, a.engine, cache), load=round(load, 2)))
            out[name] = {"median_s": statistics.median(r["s"] for r in runs),
                         "median_cpu_s": statistics.median(r["cpu_s"] for r in runs), "runs": runs}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
