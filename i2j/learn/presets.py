"""The named training recipes (``i2j train --preset NAME``), in one table.

Each preset names the :class:`i2j.learn.train.TrainConfig` fields it sets (the rest keep the
dataclass defaults), plus two recipe keys resolved when the config is made: ``input_size``
(``(width, height)`` px, with ``crop``: ``[x0, y0, x1, y1]`` fractions of the frame, on the
architecture's own input settings) and ``slack`` (``"sim"``: the simulated arm's slack zones,
``rig.sim.slack_zones()``). Options given on the command line override a preset's values.

- ``paper``: the CRV 2024 paper's recipe — VGG-16, frozen convolutions then fine-tuning, MSE,
  Adam, batch 16, 150 epochs.
- ``default``: ours — the ``fast`` model, AdamW + cosine, recent samples weighted, photometric jitter.
- ``ccr-real``: the shipped ``ccr-real`` model (docs/sensor.md) — ``default`` at 64×48 on the
  arm's part of the frame, no augmentation, 30 epochs, the newest 100 samples' drift fitted as
  sides (an offset each side of a split), one thread (its weights are reproducible bit for bit).
- ``sim``: the shipped ``sim`` model — three ``fast`` members on the simulated rig's true joint
  values at 144×96, the slack zones collapsed, the paper's perturbations as augmentation, a value
  map of 40 knots and σ per 8 bands of the reading, 40 epochs, two threads.
"""

from __future__ import annotations

from typing import Any

_DEFAULT: dict[str, Any] = dict(arch="fast", epochs=60, transfer_fraction=0.8, batch_size=32, lr=3e-3, lr_finetune=3e-4,
                                weight_decay=1e-4, optimizer="adamw", augment=None, jitter=1.0, recency_halflife=150.0,
                                cosine=True)

PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(arch="vgg16", epochs=150, transfer_fraction=0.5, batch_size=16, lr=1e-4, lr_finetune=1e-5,
                  weight_decay=0.0, optimizer="adam", augment=[], jitter=0.0, recency_halflife=None,
                  cosine=False),
    "default": dict(_DEFAULT),
    "ccr-real": dict(_DEFAULT, input_size=(64, 48), crop=[0.25, 0.0, 1.0, 0.8], recency_halflife=150.0, augment=[],
                     jitter=0.0, epochs=30, forward_block=100, forward_correction="sides", threads=1, seed=0),
    "sim": dict(_DEFAULT, arch="fast_ensemble", model_options={"members": 3}, labels="true", input_size=(144, 96),
                recency_halflife=None, augment=None, jitter=0.0, value_map=40, sigma_bins=8, slack="sim",
                epochs=40, threads=2, seed=0),
}

#: keys of a preset that are not TrainConfig fields but resolved into them
RECIPE_KEYS = ("input_size", "crop")
