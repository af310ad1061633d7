"""The named training recipes (``i2j train --preset NAME``), in one table.

Each preset names the :class:`i2j.learn.train.TrainConfig` fields it sets (the rest keep the
dataclass defaults), plus two recipe keys resolved when the config is made: ``input_size``
(``(width, height)`` px, with ``crop``: ``[x0, y0, x1, y1]`` fractions of the frame, and
``equalize``: each channel of the crop histogram-equalised, on the architecture's own input
settings) and ``slack`` (``"sim"``: the simulated arm's slack zones,
``rig.sim.slack_zones()``). Options given on the command line override a preset's values.

The samples a recipe trains on and σ's forward fit are spelt two ways, one per kind of reader:

- a network preset: top-level :data:`DATA_KEYS` — ``window``, ``dedrift``, ``sigma_calib``,
  ``sigma_history``, ``sigma_cover``, ``pretrain`` — read around the training by :mod:`i2j.learn.recipe`;
- a nearest-neighbour preset (``arch = "knn"``): inside ``model_options`` — ``window`` (the
  bank: the newest N), ``dedrift``, ``calib`` and ``history`` (σ's pseudo-origins, as
  ``sigma_calib`` and ``sigma_history``; 2σ holds 95 %, not settable), beside ``k``, ``adapt``,
  ``trim`` … — the reader's own options (:data:`i2j.learn.knn_fit.KNN_OPTIONS`), written as they
  are into its checkpoint (``config.knn``) and read by ``i2j backtest``.

One spelling would rename the keys every written kNN checkpoint holds for no change of result;
the two stay, told apart here.

The presets:

- ``paper``: the CRV 2024 paper's recipe — VGG-16, frozen convolutions then fine-tuning, MSE,
  Adam, batch 16, 150 epochs.
- ``default``: ours — the ``fast`` model, AdamW + cosine, recent samples weighted, photometric jitter.
- ``ccr-real``: the shipped ``ccr-real`` model (docs/sensor.md), chosen on the rolling-origin
  backtest with five training seeds (docs/journal/backtest.md) — ``ccr-robust``'s recipe with
  five ``fast`` members averaged (``fast_ensemble``, σ from their spread and their own σ),
  pre-trained for 20 epochs on every photograph given of the rig's current set-up (``pretrain``)
  before the newest 100 train them, σ scaled so that 2σ holds 98 % of the forward errors. Five
  networks read the next block better than one on the seeds' mean and are steadier under
  occlusion; the pre-training makes them steadier still (weights reproducible bit for bit).
- ``ccr-robust``: one such network, without the pre-training and with σ at 97 % — ``ccr-plain`` with each channel of the input raised to the
  power that puts its median at 0.5 (``equalize = "gamma"``: a gamma change leaves it nearly
  unchanged), half the training samples occluded by the paper's square, and half the training
  steps' samples swapped for a copy under an exposure change of the whole frame (``exposure``
  6: a tone-curve power between 1/6 and 6, drawn per sample, before the resize).
- ``ccr-plain``: one ``fast`` network at 64×48 on the arm's part of the frame, no augmentation,
  30 epochs, one thread, trained on the newest 100 samples only with their labels de-drifted
  (each side of b moved to the rig's state now), σ scaled so that 2σ holds 97 % of the forward
  errors at 4 pseudo-origins 50 apart: the recipe the two above build on (a change of exposure
  moves its reading by several rad).
- ``knn``: the nearest-neighbour reader (``arch = "knn"``) chosen on the backtest — 3-NN over the
  newest 100, labels de-drifted over 5 a side, σ on forward errors at 4 pseudo-origins 50 apart;
  adapted by moving the bank to the new frames' state.
- ``knn-trim``: ``knn`` with distances that leave out each pair's largest 10 % of squared
  differences, so an occlusion does not pick the neighbours (the real photographs, where the arm
  fills the crop; on the simulated rig, where it is a small part of the frame, the trim drops
  the arm itself and the reading is far worse).
- ``baseline``: issue 16's reader, the bar of the backtest — 3-NN over the newest 100, σ on a
  forward split of 20.
- ``sim``: the shipped ``sim`` model — three ``fast`` members on the simulated rig's true joint
  values at 144×96, the slack zones collapsed, the paper's perturbations as augmentation, a value
  map of 40 knots and σ per 8 bands of the reading, 40 epochs, two threads.
"""

from __future__ import annotations

from typing import Any

_DEFAULT: dict[str, Any] = dict(arch="fast", epochs=60, transfer_fraction=0.8, batch_size=32, lr=3e-3, lr_finetune=3e-4,
                                weight_decay=1e-4, optimizer="adamw", augment=None, jitter=1.0, recency_halflife=150.0,
                                cosine=True)

#: ``ccr-plain``: one network on the newest 100 real photographs (``ccr-robust`` adds the input map,
#: occlusions and exposure copies, ``ccr-real`` five such networks)
_CCR: dict[str, Any] = dict(_DEFAULT, input_size=(64, 48), crop=[0.25, 0.0, 1.0, 0.8], recency_halflife=None,
                            augment=[], jitter=0.0, epochs=30, threads=1, seed=0, window=100, dedrift=5,
                            sigma_calib=50, sigma_history=4, sigma_cover=0.97)
_ROBUST: dict[str, Any] = dict(_CCR, equalize="gamma", augment=["occlusion"], augment_p=0.5, exposure=6.0)

PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(arch="vgg16", epochs=150, transfer_fraction=0.5, batch_size=16, lr=1e-4, lr_finetune=1e-5,
                  weight_decay=0.0, optimizer="adam", augment=[], jitter=0.0, recency_halflife=None,
                  cosine=False),
    "default": dict(_DEFAULT),
    "ccr-real": dict(_ROBUST, arch="fast_ensemble", model_options={"members": 5, "sigma": "both"}, pretrain=20,
                     sigma_cover=0.98),
    "ccr-robust": dict(_ROBUST),
    "ccr-plain": dict(_CCR),
    "knn": dict(arch="knn", model_options=dict(window=100, k=3, dedrift=5, calib=50, history=4, adapt="shift")),
    "knn-trim": dict(arch="knn", model_options=dict(window=100, k=3, dedrift=5, calib=50, history=4, adapt="shift",
                                                    trim=0.1)),
    "baseline": dict(arch="knn", model_options=dict(window=100, k=3, dedrift=0, calib=20, history=1)),
    "sim": dict(_DEFAULT, arch="fast_ensemble", model_options={"members": 3}, labels="true", input_size=(144, 96),
                recency_halflife=None, augment=None, jitter=0.0, value_map=40, sigma_bins=8, slack="sim",
                epochs=40, threads=2, seed=0),
}

#: keys of a preset that say which samples train and how σ is fitted (:mod:`i2j.learn.recipe`):
#: ``window`` (the newest N before the end; 0: all), ``dedrift`` (labels de-drifted over N a side;
#: 0: off), ``sigma_calib`` and ``sigma_history`` (σ scaled on the forward errors of the same recipe
#: at ``sigma_history`` pseudo-origins ``sigma_calib`` samples apart, 2σ holding ``sigma_cover`` of
#: them, default 0.95; 0: off), ``pretrain`` (epochs of a pre-training on every sample given whose labels
#: lie in the window's range, labels de-drifted, that the window's training then starts from at
#: the fine-tuning rate; 0: off)
DATA_KEYS = ("window", "dedrift", "sigma_calib", "sigma_history", "sigma_cover", "pretrain")
#: keys of a preset that are not TrainConfig fields but resolved into them (or, DATA_KEYS, read by
#: the recipe around the training)
RECIPE_KEYS = ("input_size", "crop", "equalize") + DATA_KEYS


def data_options(preset: str) -> dict[str, float]:
    """The preset's :data:`DATA_KEYS` that are set (an empty dict: plain training on every sample given)."""
    return {k: (float(v) if k == "sigma_cover" else int(v)) for k, v in (PRESETS.get(preset) or {}).items()
            if k in DATA_KEYS and v}
