"""A simulated data set in a scene's look, its slack zones drawn anew for every block of samples.

The simulated rig's acquisition (:func:`rig.acquisition.simulate_dataset`) drives servos and
draws the default scene; this draws the picture straight at the drawn joint values (label = true
value: no servo between them) in a :class:`rig.sim.render.Look` — e.g. ``ccr``, framed and shaped
like the real photographs — for pre-training a network that is then fine-tuned on photographs.
As on the real rig, the tendons' slack is not the same from one session to the next: every
``block`` samples the upper segment's straight point ``b_zero``, right-hand slack ``b_slack`` and
left stop ``b_limit`` are drawn anew around the look's (:data:`SLACK_SPREAD`). With ``randomize``
each frame is domain-randomised as :func:`rig.sim.render.render` does (background variant, pose,
gain, gamma, white balance, blur, noise, JPEG).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from rig.sim.arm import A_SETPOINTS
from rig.sim.default import LIMITS  # the draws' joint limits, rad (the real labels' ranges)
from rig.sim.render import look_of, render

#: Half-widths (rad) of the uniform draws around the look's slack parameters, per block.
SLACK_SPREAD = {"b_zero": 0.35, "b_slack": 0.75, "b_limit": 0.6}


def block_params(look, seed: int, block: int):
    """The arm of block ``block`` (0-based): the look's with its slack drawn from ``(seed, block)``."""
    p = look_of(look).params
    rng = np.random.default_rng([int(seed), 7, int(block)])
    draw = {k: getattr(p, k) + rng.uniform(-w, w) for k, w in SLACK_SPREAD.items()}
    draw["b_slack"] = max(0.0, draw["b_slack"])
    return dataclasses.replace(p, **draw)


def simulate_look_dataset(out: str | Path, n: int, *, look: str = "ccr", seed: int = 0, block: int = 100,
                          randomize: bool = True, a_values: tuple[float, ...] | None = A_SETPOINTS,
                          size: tuple[int, int] = (480, 330), progress: bool = False) -> dict:
    """Write ``n`` samples into a new data set ``out``: joint a drawn from ``a_values`` (None:
    uniform in :data:`LIMITS`), b uniform in its limits, the picture in ``look`` (``[H, W, 3]``
    BGR at ``size`` = (W, H)), the arm of every ``block`` samples from :func:`block_params`.
    The same arguments give the same data set. Returns a summary (count, seconds, the blocks' slack)."""
    from rig.dataset import DatasetWriter
    from rig.errors import DatasetError

    out = Path(out)
    if (out / "labels.csv").exists():
        raise DatasetError(f"{out} already holds a data set: a look's data set is written whole, choose another --out")
    if n < 1 or block < 1:
        raise DatasetError(f"--n {n} and the block {block} must be ≥ 1")
    lk = look_of(look)
    rng = np.random.default_rng([int(seed), 3])
    meta = {"rig": f"sim, look {lk.name}", "seed": int(seed), "randomize": bool(randomize), "block": int(block),
            "image_size": list(size), "targets": "setpoints" if a_values else "uniform", "units": "rad",
            "arm": lk.params.as_dict(), "slack_spread": dict(SLACK_SPREAD)}
    t0, blocks = time.perf_counter(), []
    with DatasetWriter(out, ["a", "b"], meta, fsync=False) as w:
        for i in range(n):
            if i % block == 0:
                params = block_params(lk, seed, i // block)
                blocks.append({k: round(float(getattr(params, k)), 4) for k in SLACK_SPREAD})
            a = float(rng.choice(a_values)) if a_values else float(rng.uniform(*LIMITS["a"]))
            q = {"a": a, "b": float(rng.uniform(*LIMITS["b"]))}
            img = render(q, size[0], size[1], randomize=randomize, rng=rng, look=lk, params=params)
            w.append(img, q, q)
    return {"count": n, "look": lk.name, "seconds": round(time.perf_counter() - t0, 1), "blocks": blocks}
