"""Training: the paper's two stages, our better defaults, resumable, deterministic, DDP-ready.

Two stages, as the paper does them: ``transfer`` (the convolutions frozen, only the head learns)
and ``finetune`` (everything learns, at a lower learning rate). The paper's preset is VGG-16,
300×300 nearest-neighbour input, MSE, Adam, batch 16, 150 epochs. Our default preset trains the
``fast`` model from scratch (so its first stage trains everything), weights recent samples more
(the real rig drifts: DESIGN.md), augments photometrically, and fits σ.

The value is trained with MSE on labels normalised per joint; σ with a Gaussian negative
log-likelihood on the *detached* value (the value is what MSE made it, σ learns how wrong it
tends to be). After training, σ is calibrated by one scale factor per joint on held-out
residuals (see :func:`i2j.learn.sigma_fit.calibrate`), so that 2σ holds about 94 % of the errors.

Under ``torchrun`` (``WORLD_SIZE`` > 1) the same code joins a process group (gloo on CPU, NCCL
on GPU), wraps the model in DistributedDataParallel, splits every epoch's samples between
ranks, and lets rank 0 alone write files.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from i2j.errors import CheckpointError, TrainError
from i2j.learn.data import exposed_inputs, index_ranges, load_inputs
from i2j.learn.drift import apply_sides, fit_affine, fit_offset, fit_sides
from i2j.learn.presets import PRESETS, RECIPE_KEYS
from i2j.learn.sigma_fit import calibrate
from i2j.learn.slack_fit import check_zones, fit_slack, parse_slack, visible_labels
from i2j.learn.value_map_fit import fit_value_map
from i2j.sensor.checkpoint import model_from_checkpoint, nonfinite_tensors, read_checkpoint, save_checkpoint
from i2j.sensor.models import JointNet, build_model, canonical_arch, default_preprocess
from i2j.sensor.preprocess import Preprocess
from i2j.sensor.readout import SIGMA_FLOOR_RAD, ReadOut
from i2j.sensor.slack import serve as serve_slack
from i2j.sensor.value_map import apply_value_map

@dataclass
class TrainConfig:
    """Everything that decides a training run (stored in the checkpoint).

    Attributes:
        arch: ``fast`` | ``vgg16`` | a comparison backbone.
        preset: the preset the other fields started from (``default`` | ``paper``).
        epochs: total epochs, both stages together.
        transfer_fraction: share of the epochs in the first stage (frozen convolutions when the
            model starts from pretrained weights; all layers otherwise).
        batch_size: samples per step (all ranks together under DDP).
        lr, lr_finetune: learning rates of the two stages.
        weight_decay, optimizer: ``adam`` | ``adamw``.
        cosine: cosine decay of the learning rate inside each stage.
        seed: decides initialisation, sample order, augmentation and dropout.
        augment: names of :mod:`i2j.perturb` perturbations applied at random (None: all; []: none).
        augment_p: probability that a sample gets one of those perturbations.
        exposure: the largest exposure change trained on, as the power of a tone curve (0: off;
            e.g. 6). Each training sample also gets two copies, the whole frame's levels raised
            to a power drawn log-uniform in [1, exposure) (darker) and, independently, in
            (1/exposure, 1] (brighter) before the crop and resize
            (:func:`i2j.learn.data.exposed_inputs`); a step swaps a sample for one of its copies
            with probability ``exposure_p``. The copies are drawn from ``seed`` once, so an
            ensemble's members share them (their swaps differ). The paper's γ 0.2 is the power 5,
            γ 2 the power 0.5.
        exposure_p: that probability.
        jitter: strength of our photometric/shift jitter (0 off, 1 default).
        recency_halflife: samples are drawn with weight 2^-(age / halflife), age counted in
            samples back from the newest training sample (None: uniform).
        sigma_weight: weight of the σ head's NLL term.
        value_loss: ``mse`` (the value by mean squared error, σ by an NLL on the detached value)
            or ``beta_nll`` (value and σ together by the β-NLL of Seitzer et al. 2022, β = 0.5:
            each sample's Gaussian NLL weighted by its own detached σ, so the value's gradient is
            error / σ). Where the image cannot tell the joint apart (tendon slack) a sample's
            error is irreducible; under MSE those samples dominate the gradient noise and blur
            the value elsewhere, under β-NLL their large σ turns them down.
        input: input settings (``Preprocess`` dict) or None for the architecture's default.
        weights: a local torchvision VGG-16 weights file (``--weights``), or None.
        model_options: extra constructor options of the model.
        threads: torch CPU threads (0: leave as is).
        labels: train on ``label`` (the commanded value, as the paper) or ``true`` (the true
            value, known in simulation).
        forward_block: drift extrapolation (0: off). The same recipe is trained once more without
            the newest ``forward_block`` training samples and scored on them; the per-joint line
            ``true ≈ a + k·predicted`` fitted there (how the rig drifted over one block) is applied
            to the final model, and σ is calibrated on the forward block's residuals of the
            *corrected* reading (its σ includes the line's gain k once, as served).
        forward_correction: the drift fitted on the forward block: ``line`` (``true ≈ a +
            k·predicted``, folded into the output map) or ``sides`` (an offset each side of a split
            of the readings, :func:`i2j.learn.drift.fit_sides`: each tendon drifts on its own; stored as
            the joint's value map).
        forward_sigma: which residuals of the corrected reading fit σ's scale with a forward block
            (see :data:`FORWARD_SIGMA`): ``next`` (default) — a second forward split, the line of
            the block before applied to the newest block, so the line's own extrapolation error is
            in σ (one more training; needs 3 blocks, else ``cross``); ``cross`` — the block's two
            halves, each scored with the line fitted on the other; ``in-sample`` — the line fitted
            on the residuals it scores (optimistic about the next block).
        sigma_bins: σ calibrated per band of the predicted value as well (0: one scale per joint;
            validation set only): see :func:`i2j.learn.sigma_fit.calibrate`.
        value_map: knots of a monotone correction of each joint's reading fitted on the
            validation set (:mod:`i2j.sensor.value_map`; 0: off). It removes the network's systematic
            compression of the reading; σ is then calibrated on the corrected reading.
        slack: ``{joint: [[lo, hi], ...]}`` (rad): stretches over which the picture does not
            change (:mod:`i2j.sensor.slack`). The network learns those joints' visible coordinate (the
            zones collapsed); on the validation set (required, with ``value_map``) a value map
            and σ are fitted in that coordinate, and readings are taken back to the joint by the
            posterior of :func:`i2j.sensor.slack.invert` (the joint's σ scale and bands fitted after).
        init: a checkpoint whose network weights the training starts from (pre-training, e.g. on
            the simulated rig, then fine-tuning here), or None (seeded random weights). It must
            hold the same architecture, model options, joints and input size (:func:`init_weights`);
            the output map still starts at this training's labels' mean and spread.
    """

    arch: str = "fast"
    preset: str = "default"
    epochs: int = 60
    transfer_fraction: float = 0.8
    batch_size: int = 32
    lr: float = 3e-3
    lr_finetune: float = 3e-4
    weight_decay: float = 1e-4
    optimizer: str = "adamw"
    cosine: bool = True
    seed: int = 0
    augment: list[str] | None = None
    augment_p: float = 0.2
    exposure: float = 0.0
    exposure_p: float = 0.5
    jitter: float = 1.0
    recency_halflife: float | None = 150.0
    sigma_weight: float = 0.5
    value_loss: str = "mse"
    input: dict | None = None
    weights: str | None = None
    model_options: dict = field(default_factory=dict)
    threads: int = 0
    labels: str = "label"
    forward_block: int = 0
    forward_sigma: str = "next"
    forward_correction: str = "line"
    sigma_bins: int = 0
    value_map: int = 0
    slack: dict = field(default_factory=dict)
    init: str | None = None

    @classmethod
    def from_preset(cls, preset: str = "default", joints: Sequence[str] | None = None, **overrides) -> "TrainConfig":
        """The recipe ``preset`` (:data:`i2j.learn.presets.PRESETS`) with ``overrides`` on top;
        ``joints`` (the data set's) resolve a preset's ``slack = "sim"``."""
        if preset not in PRESETS:
            raise TrainError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
        kw = dict(PRESETS[preset])
        recipe = {k: kw.pop(k) for k in RECIPE_KEYS if k in kw}
        if isinstance(kw.get("slack"), str):
            kw["slack"] = {n: [list(z) for z in zs] for n, zs in parse_slack([kw["slack"]], _slack_joints(joints)).items()}
        kw.update({k: v for k, v in overrides.items() if v is not None or k in ("recency_halflife", "augment")})
        if recipe and "input" not in overrides:
            base = default_preprocess(canonical_arch(kw.get("arch", "fast"))).to_dict()
            if "input_size" in recipe:
                base["width"], base["height"] = recipe["input_size"]
            if "crop" in recipe:
                base["crop"] = list(recipe["crop"])
            if "equalize" in recipe:
                base["equalize"] = str(recipe["equalize"])
            kw["input"] = Preprocess.from_dict(base).to_dict()
        names = {f.name for f in fields(cls)}
        bad = [k for k in kw if k not in names]
        if bad:
            raise TrainError(f"unknown training options {bad}")
        return cls(preset=preset, **kw)

    def preprocess(self) -> Preprocess:
        return Preprocess.from_dict(self.input) if self.input else default_preprocess(self.arch)

    def stages(self) -> list[tuple[str, int, float]]:
        """``[(name, epochs, lr), ...]``."""
        n1 = int(round(self.epochs * self.transfer_fraction))
        first = "transfer" if self.weights else "train"
        out = [(first, n1, self.lr), ("finetune", self.epochs - n1, self.lr_finetune)]
        return [s for s in out if s[1] > 0]

    def to_dict(self) -> dict:
        return asdict(self)


def _slack_joints(joints: Sequence[str] | None) -> list[str]:
    """The joints a preset's slack spec is resolved against: the data set's, else the simulated rig's."""
    if joints is not None:
        return list(joints)
    from rig.sim.arm import slack_zones

    return list(slack_zones())


@dataclass
class TrainResult:
    checkpoint_path: Path | None
    sensor: Any  # i2j.sensor.JointSensor
    history: list[dict]
    calibration: dict
    seconds: float


# ------------------------------------------------------------------------------------------
# Distributed helpers: the same code runs alone or under torchrun.


def _dist_init() -> tuple[int, int]:
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), dist.get_world_size()


# ------------------------------------------------------------------------------------------
# Data: decoded and resized once, kept as uint8.


def _perturb_fn(names: list[str] | None) -> tuple[Callable | None, list[str]]:
    try:
        from i2j import perturb as P
    except Exception:
        return None, []
    chosen = list(P.PERTURBATIONS) if names is None else list(names)
    bad = [n for n in chosen if n not in P.PERTURBATIONS]
    if bad:
        raise TrainError(f"unknown perturbations {bad}: choose from {list(P.PERTURBATIONS)}")
    return P.perturb, chosen


def occlusion_side_on_input(pre: Preprocess) -> float:
    """The occlusion's side (px at 1080×720, :data:`i2j.perturb.PARAMS`) that, drawn on the network's
    input, covers the share of it that the paper's square covers of the whole frame when the input
    is a crop of ``crop_area`` of that frame: the paper's 200 px over √(crop area)."""
    from i2j.perturb import PAPER_OCCLUSION_PX

    if pre.crop is None:
        return float(PAPER_OCCLUSION_PX)
    x0, y0, x1, y1 = pre.crop
    return float(PAPER_OCCLUSION_PX / math.sqrt((x1 - x0) * (y1 - y0)))


def jitter(x: torch.Tensor, g: torch.Generator, strength: float) -> torch.Tensor:
    """Photometric jitter and small shifts, on a float batch [N,3,H,W] in [0,1]."""
    n = x.shape[0]
    s = strength
    u = lambda *shape: torch.rand(*shape, generator=g)
    gain = 1 + s * 0.35 * (2 * u(n, 1, 1, 1) - 1)
    chan = 1 + s * 0.08 * (2 * u(n, 3, 1, 1) - 1)
    bias = s * 0.08 * (2 * u(n, 1, 1, 1) - 1)
    gamma = torch.exp(s * 0.35 * (2 * u(n, 1, 1, 1) - 1))
    x = (x.clamp(1e-4, 1) ** gamma) * gain * chan + bias
    # a shift of up to ~3 % of the frame: the camera or the rig moved a little
    h, w = x.shape[-2:]
    dx = int(round(float(s * 0.03 * w * (2 * u(1) - 1))))
    dy = int(round(float(s * 0.03 * h * (2 * u(1) - 1))))
    if dx or dy:
        x = torch.roll(x, shifts=(dy, dx), dims=(2, 3))
    noise = s * 0.02 * u(1)
    x = x + noise * torch.randn(x.shape, generator=g)
    return x.clamp_(0, 1)


def recency_weights(n: int, halflife: float | None) -> np.ndarray:
    """Weights of samples 0..n-1 in time order, the newest weighing 1 (uniform when None)."""
    if not halflife:
        return np.ones(n)
    age = np.arange(n)[::-1].astype(float)
    return 0.5 ** (age / float(halflife))


# ------------------------------------------------------------------------------------------
# The loop.


def predict_arrays(model: JointNet, pre: Preprocess, X: np.ndarray, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """uint8 inputs [N,H,W,3] → (value [N,J] rad, raw σ [N,J] rad before calibration)."""
    model.eval()
    vs, ss = [], []
    with torch.inference_mode():
        for i in range(0, len(X), batch):
            v, ls = model(pre.tensor(X[i : i + batch]))
            vs.append(v.numpy())
            ss.append(torch.exp(ls).numpy())
    if not vs:
        j = model.n_joints
        return np.zeros((0, j)), np.zeros((0, j))
    return np.concatenate(vs).astype(np.float64), np.concatenate(ss).astype(np.float64)


def value_sigma_loss(err: torch.Tensor, log_sigma: torch.Tensor, config: "TrainConfig") -> torch.Tensor:
    """The training loss of one batch from the normalised errors ``err`` [N, J] (value − label,
    over the joint's label spread) and the normalised ``log_sigma`` [N, J] (the same units).

    ``mse``: mean squared error for the value plus ``sigma_weight`` × a Gaussian NLL of σ on the
    detached error (σ learns how wrong the value is without pulling it). ``beta_nll`` (β = 0.5):
    mean of σ^(2β)·NLL with σ^(2β) detached, so a sample's value gradient is err / σ: samples
    the network knows it cannot resolve weigh less.
    """
    if config.value_loss == "beta_nll":
        full = log_sigma + 0.5 * err ** 2 * torch.exp(-2 * log_sigma)
        return (torch.exp(log_sigma).detach() * full).mean()
    nll = (log_sigma + 0.5 * err.detach() ** 2 * torch.exp(-2 * log_sigma)).mean()
    return (err ** 2).mean() + config.sigma_weight * nll


def fit(model: JointNet, pre: Preprocess, X: np.ndarray, Y: np.ndarray, config: TrainConfig,
        val: tuple[np.ndarray, np.ndarray] | None = None, progress: bool = True,
        state: dict | None = None, on_epoch: Callable[[dict, dict], None] | None = None,
        stop_after: int | None = None, exposed: np.ndarray | None = None) -> list[dict]:
    """Train ``model`` in place on uint8 inputs ``X [N,H,W,3]`` and labels ``Y [N,J]`` (rad, time order);
    ``exposed`` [2, N, H, W, 3]: their exposure copies (``config.exposure``), or None.

    ``state`` (from a checkpoint's ``train_state``) resumes after its last finished epoch;
    ``on_epoch(entry, train_state)`` is called after every epoch (rank 0 writes checkpoints there).
    ``stop_after`` ends the run after that epoch, as an interruption would (time-boxed runs, tests).
    Returns the history (one dict per epoch).
    """
    rank, world = _dist_init()
    if config.threads:
        torch.set_num_threads(config.threads)
    if len(X) < 2:
        raise TrainError(f"training needs at least 2 samples, got {len(X)}")
    n, J = Y.shape
    if state is None:  # the output map starts at the labels' mean and spread
        model.set_output_affine(Y.mean(0), np.maximum(Y.std(0), 1e-3))
    w = recency_weights(n, config.recency_halflife)
    w_t = torch.as_tensor(w / w.sum(), dtype=torch.float64)
    history: list[dict] = list(state["history"]) if state else []
    start_epoch = int(state["epoch"]) if state else 0
    net: nn.Module = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    per_rank = max(1, config.batch_size // world)
    steps = max(1, n // (per_rank * world))
    batches = _Batches(model, net, pre, X, Y, config, exposed)
    bar = _progress_bar(progress and rank == 0, config, start_epoch)

    epoch = 0
    opt = None
    opt_stage = None
    for stage, n_ep, lr0 in config.stages():
        frozen = stage == "transfer"
        params = _stage_parameters(model, frozen)
        for e in range(n_ep):
            epoch += 1
            if epoch <= start_epoch or (stop_after is not None and epoch > stop_after):
                continue
            if opt is None or opt_stage != stage:
                opt, opt_stage = _open_optimizer(params, stage, lr0, config, state), stage
            g, rng, order = _epoch_draws(config.seed, epoch, w_t, steps, per_rank, world, rank)
            net.train()
            if frozen:
                _freeze_backbone_norms(model)
            lrs = [_step_lr(config, lr0, e, s, steps, n_ep) for s in range(steps)]
            loss = batches.epoch(opt, order, lrs, g, rng)
            entry = _epoch_entry(model, pre, val, J, world,
                                 {"epoch": epoch, "stage": stage, "lr": float(opt.param_groups[0]["lr"]),
                                  "train_loss": loss})
            history.append(entry)
            if bar is not None:
                bar.set_postfix({k: f"{entry[k]:.3g}" for k in ("train_loss", "val_mae") if k in entry})
                bar.update(1)
            if on_epoch is not None and rank == 0:
                on_epoch(entry, {"epoch": epoch, "stage": stage, "optimizer": opt.state_dict(), "history": history})
    _fit_finish(model, bar, world)
    return history


def _progress_bar(show: bool, config: TrainConfig, start_epoch: int):
    """A tqdm bar over the epochs on stderr, or None when ``show`` is false."""
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=config.epochs, initial=start_epoch, desc=f"train {config.arch}", unit="epoch", file=sys.stderr)


def _stage_parameters(model: JointNet, frozen: bool) -> list:
    """Freeze (or thaw) the backbone for a stage; the parameters the stage trains."""
    for p in model.backbone_parameters():
        p.requires_grad_(not frozen)
    return [p for p in model.parameters() if p.requires_grad]


def _epoch_draws(seed: int, epoch: int, w_t: torch.Tensor, steps: int, per_rank: int, world: int, rank: int):
    """Everything random in one epoch derives from (seed, epoch): resumable and identical.

    Seeds torch's global generator and returns ``(g, rng, order)``: a torch generator (sampling,
    jitter), a numpy generator (augmentation) and this rank's sample indices ``[steps, per_rank]``
    drawn by the recency weights ``w_t``."""
    torch.manual_seed(seed * 100003 + epoch)
    g = torch.Generator().manual_seed(seed * 7919 + epoch)
    rng = np.random.default_rng([seed, epoch])
    order = torch.multinomial(w_t, steps * per_rank * world, replacement=True, generator=g)
    return g, rng, order.view(steps, world, per_rank)[:, rank]


def _open_optimizer(params: list, stage: str, lr0: float, config: TrainConfig, state: dict | None):
    """The optimiser of one stage, at learning rate ``lr0``; resumed from ``state`` where it was saved in that stage."""
    cls = torch.optim.AdamW if config.optimizer == "adamw" else torch.optim.Adam
    opt = cls(params, lr=lr0, weight_decay=config.weight_decay)
    if state and state.get("stage") == stage and state.get("optimizer"):
        try:
            opt.load_state_dict(state["optimizer"])
        except Exception:
            pass  # a changed parameter set: start the optimiser afresh
    return opt


def _freeze_backbone_norms(model: JointNet) -> None:
    """Frozen convolutions keep their batch-norm statistics too: those batch norms go to eval mode."""
    frozen_ids = {id(p) for p in model.backbone_parameters()}
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d) and any(id(p) in frozen_ids for p in m.parameters()):
            m.eval()


def _step_lr(config: TrainConfig, lr0: float, e: int, s: int, steps: int, n_ep: int) -> float:
    """The learning rate of step ``s`` of epoch ``e`` (both 0-based) of a stage of ``n_ep`` epochs:
    ``lr0``, or with ``config.cosine`` a cosine from ``lr0`` down to 5 % of it over the stage."""
    if not config.cosine:
        return lr0
    frac = ((e * steps + s) / max(1, n_ep * steps))
    return lr0 * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))


class _Batches:
    """The training steps of :func:`fit` over inputs ``X [N,H,W,3]`` (uint8) and labels ``Y [N,J]`` (rad)."""

    def __init__(self, model: JointNet, net: nn.Module, pre: Preprocess, X: np.ndarray, Y: np.ndarray,
                 config: TrainConfig, exposed: np.ndarray | None = None) -> None:
        self.net, self.pre, self.X, self.config, self.exposed = net, pre, X, config, exposed
        self.scale_t = model.out_scale.clone()
        self.pfn, self.pnames = _perturb_fn(config.augment)
        self.params = {"occlusion": {"side_at_1080x720": occlusion_side_on_input(pre)}}
        self.Yt = torch.as_tensor(Y, dtype=torch.float32)

    def inputs(self, idx: np.ndarray, g: torch.Generator, rng: np.random.Generator) -> torch.Tensor:
        """The network's input batch for samples ``idx``: some swapped for an exposure copy
        (``exposure``), perturbed (``augment``), preprocessed, jittered."""
        config, xb = self.config, self.X[idx]
        if self.exposed is not None and config.exposure_p > 0:
            swap = rng.random(len(idx)) < config.exposure_p
            copy = rng.integers(len(self.exposed), size=len(idx))
            xb = np.where(swap[:, None, None, None], self.exposed[copy, idx], xb)
        if self.pfn is not None and config.augment_p > 0 and self.pnames:
            xb = xb.copy()
            for k in range(len(xb)):
                if rng.random() < config.augment_p:
                    name = self.pnames[int(rng.integers(len(self.pnames)))]
                    xb[k] = self.pfn(xb[k], name, rng, **self.params.get(name, {}))
        x = self.pre.tensor(xb)
        if config.jitter > 0 and self.pre.mean is None and self.pre.std is None:  # jitter works on [0, 1] images
            x = jitter(x, g, config.jitter).contiguous(memory_format=torch.channels_last)
        return x

    def epoch(self, opt, order: torch.Tensor, lrs: list[float], g: torch.Generator, rng: np.random.Generator) -> float:
        """One epoch: step ``s`` trains on samples ``order[s]`` at learning rate ``lrs[s]``.
        Returns the mean normalised MSE of the value over the steps."""
        tot = 0.0
        for s, lr in enumerate(lrs):
            for gp in opt.param_groups:
                gp["lr"] = lr
            idx = order[s].numpy()
            x = self.inputs(idx, g, rng)
            yb = self.Yt[idx]
            value, log_sigma = self.net(x)
            err = (value - yb) / self.scale_t
            mse = (err ** 2).mean()
            loss = value_sigma_loss(err, log_sigma - torch.log(self.scale_t), self.config)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(mse.detach())
        return tot / len(lrs)


def _epoch_entry(model: JointNet, pre: Preprocess, val, J: int, world: int, entry: dict) -> dict:
    """``entry`` (one epoch's history) with its train loss averaged over ranks and the validation MAE (rad)."""
    if world > 1:
        import torch.distributed as dist

        t = torch.tensor([entry["train_loss"]])
        dist.all_reduce(t)
        entry["train_loss"] = float(t) / world
    if val is not None and len(val[0]):
        v, _ = predict_arrays(model, pre, val[0])
        err = np.abs(v - val[1])
        entry["val_mae"] = float(err.mean())
        for j in range(J):
            entry[f"val_mae_{j}"] = float(err[:, j].mean())
    return entry


def _fit_finish(model: JointNet, bar, world: int) -> None:
    """After the last epoch: close the bar, share rank 0's batch-norm statistics, thaw, eval mode."""
    if bar is not None:
        bar.close()
    if world > 1:  # batch-norm statistics are per rank: rank 0's become everyone's
        import torch.distributed as dist

        for b in model.buffers():
            dist.broadcast(b, 0)
    for p in model.parameters():
        p.requires_grad_(True)
    model.eval()


# ------------------------------------------------------------------------------------------
# From a data set to a checkpoint.


def _write_curves(history: list[dict], out: Path) -> tuple[Path, Path | None]:
    """Learning curves beside the checkpoint: ``NAME.curves.csv`` and ``NAME.curves.png``."""
    csv_path = out.with_suffix(".curves.csv")
    keys: list[str] = []
    for h in history:
        keys += [k for k in h if k not in keys]
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for h in history:
            w.writerow(h)
    png = out.with_suffix(".curves.png")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ep = [h["epoch"] for h in history]
        ax.plot(ep, [h["train_loss"] for h in history], label="train loss (MSE, normalised)")
        if any("val_mae" in h for h in history):
            ax.plot([h["epoch"] for h in history if "val_mae" in h],
                    [h["val_mae"] for h in history if "val_mae" in h], label="validation MAE (rad)")
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(png, dpi=100)
        plt.close(fig)
    except Exception:  # a plot is a convenience; the CSV is the record
        png = None
    return csv_path, png


def train(ds, train_idx: Sequence[int], val_idx: Sequence[int] | None, config: TrainConfig,
          out: str | os.PathLike | None = None, progress: bool = True, resume: bool = False,
          stop_after: int | None = None) -> TrainResult:
    """Train ``config.arch`` on samples ``train_idx`` of ``ds`` (a :class:`rig.dataset.Dataset`).

    Validation samples ``val_idx`` give the per-epoch ``val_mae`` and the σ calibration (without
    them σ is calibrated on the training residuals, which flatters it; the checkpoint says which).
    With ``out`` the checkpoint is written after every epoch (resumable with ``resume=True``) and
    the learning curves beside it. Samples are taken in the order given (time order matters
    for recency weighting).
    """
    from i2j.sensor import JointSensor

    t_start = time.time()
    config = replace(config, arch=canonical_arch(config.arch))
    rank, world = _dist_init()
    train_idx, val_idx = list(train_idx), list(val_idx or [])
    if len(train_idx) < 2:
        raise TrainError(f"need at least 2 training samples, got {len(train_idx)}")
    joints = list(ds.joints)
    pre = config.preprocess()
    out_path = Path(out) if out else None
    model, state, init = _start_model(config, joints, pre, out_path, resume)
    _check_recipe(config, val_idx)
    zones = check_zones(config.slack, ds.joints)
    config = replace(config, slack={n: [list(z) for z in zs] for n, zs in zones.items()})
    Y, Yv, X, Xv, exposed = _load_data(ds, config, train_idx, val_idx, pre, progress and rank == 0)
    provenance = _provenance(ds, train_idx, val_idx, Y, joints)
    if init is not None:
        provenance["init"] = init

    def on_epoch(entry, train_state):
        if out_path is not None:
            save_checkpoint(out_path, _pack(model, config, pre, joints, provenance, train_state["history"], {},
                                            train_state))
            _write_curves(train_state["history"], out_path)

    # with slack zones the network is fitted (and its per-epoch val_mae scored) on the visible
    # coordinate; the value map and σ below are fitted against the joint itself
    history = _fit_model(model, pre, X, visible_labels(Y, joints, zones), config,
                         val=(Xv, visible_labels(Yv, joints, zones)) if len(Xv) else None, progress=progress,
                         state=state, on_epoch=on_epoch, stop_after=stop_after, exposed=exposed)
    if stop_after is not None and len(history) < config.epochs:
        return TrainResult(out_path, None, history, {}, time.time() - t_start)
    _check_finite(model, pre, X, config)
    fb = int(config.forward_block or 0)
    if fb and len(train_idx) >= 2 * fb:
        calibration = _forward_correct(model, pre, X, Y, config, joints, fb, progress, provenance, train_idx,
                                       val=(Xv, Yv, val_idx), exposed=exposed)
    elif len(Xv):
        calibration = _calibrate_on_validation(model, pre, X, Y, Xv, Yv, val_idx, joints, zones, config, provenance)
    else:
        v, s = predict_arrays(model, pre, X)
        calibration = calibrate(v, s, Y, joints, on="training residuals (no validation set: optimistic)")
    _apply_sigma_floor(model, pre, X, Y, joints, calibration)
    final = _pack(model, config, pre, joints, provenance, history, calibration,
                  {"epoch": len(history), "stage": history[-1]["stage"] if history else "",
                   "optimizer": None, "history": history})
    if out_path is not None and rank == 0:
        save_checkpoint(out_path, final)
        _write_curves(history, out_path)
    return TrainResult(out_path, JointSensor.from_checkpoint(final), history, calibration, time.time() - t_start)


def _check_finite(model: JointNet, pre: Preprocess, X: np.ndarray, config: TrainConfig) -> None:
    """Refuse a diverged training (non-finite weights or readings on its own inputs) with one line,
    before σ's calibration would fail on it."""
    bad = nonfinite_tensors(model.state_dict())
    v, s = predict_arrays(model, pre, X[:256])
    if bad or not (np.isfinite(v).all() and np.isfinite(s).all()):
        raise TrainError(f"the training diverged (non-finite {'weights ' + bad[0] if bad else 'readings'} after "
                         f"{config.epochs} epochs at lr {config.lr:g} / {config.lr_finetune:g}"
                         f"{', from --init ' + str(config.init) if config.init else ''}): lower --lr or change the seed")


def _start_model(config: TrainConfig, joints: list[str], pre: Preprocess, out_path: Path | None,
                 resume: bool) -> tuple[JointNet, dict | None, dict | None]:
    """The model to train, seeded by ``config.seed`` (with ``config.weights``: VGG-16's ImageNet
    convolutions; with ``config.init``: that checkpoint's weights), or with ``resume`` the one in
    ``out_path`` → ``(model, train_state or None, provenance["init"] or None)``."""
    from i2j.sensor.models.vgg16 import VGG16Joints, load_imagenet_features

    torch.manual_seed(config.seed)
    model = build_model(config.arch, len(joints), pre, **config.model_options)
    if config.weights:
        if not isinstance(model, VGG16Joints):
            raise TrainError(f"--weights loads torchvision VGG-16 convolutions: it needs --arch vgg16, not {config.arch}")
        load_imagenet_features(model, config.weights)
    if resume and config.arch == "fast_ensemble":
        raise TrainError("--resume works for single models; an ensemble trains its members in one run")
    if resume and config.init:
        raise TrainError("--init and --resume: a resumed run continues its own checkpoint; give one of them")
    init = init_weights(model, config, joints, pre) if config.init else None
    if not resume:
        return model, None, init
    if out_path is None or not out_path.is_file():
        raise TrainError(f"--resume: no checkpoint at {out_path} to resume from")
    d = read_checkpoint(out_path)
    if not d.get("train_state"):
        raise TrainError(f"--resume: {out_path} has no training state (a shipped or stripped file)")
    if d["arch"] != config.arch:
        raise TrainError(f"--resume: {out_path} holds a {d['arch']!r} model, the run asks for {config.arch!r}")
    _check_resumable(d, config, joints, pre, out_path)
    return model_from_checkpoint(d, str(out_path)), d["train_state"], None


def init_weights(model: JointNet, config: TrainConfig, joints: list[str], pre: Preprocess) -> dict:
    """Load the network weights of the checkpoint ``config.init`` into ``model`` (in place); returns
    what they were trained on (``provenance["init"]``: the file's name, its data set and range).

    Refused, with one line naming what differs, unless the checkpoint holds the same architecture,
    model options, joints (names, in order) and input size (width × height, colour) as this run;
    its crop, interpolation and normalisation may differ (what the weights see is still an image
    of that size). The training state, calibration and value maps are not taken over."""
    from i2j.sensor.joint_sensor import resolve_model_path

    src = str(config.init)
    try:
        d = read_checkpoint(resolve_model_path(src))
    except (CheckpointError, OSError) as e:
        raise TrainError(f"--init {src}: {e}") from None
    theirs = Preprocess.from_dict(d["preprocess"])
    for what, a, b in (("architecture", d.get("arch"), config.arch),
                       ("model options", dict(d.get("model_options") or {}), dict(config.model_options)),
                       ("joints", list(d.get("joints") or []), list(joints)),
                       ("input size", [theirs.width, theirs.height, theirs.color], [pre.width, pre.height, pre.color])):
        if a != b:
            raise TrainError(f"--init {src}: the checkpoint holds {what} {a}, this training has {b}: "
                             "pre-train with the same architecture, options, joints and --input")
    try:
        model.load_state_dict(d["state_dict"])
    except (RuntimeError, KeyError) as e:
        raise TrainError(f"--init {src}: its weights do not fit a {config.arch!r} model ({str(e).splitlines()[0]})") from None
    p = d.get("provenance") or {}
    return {"checkpoint": Path(src).name, "dataset_name": p.get("dataset_name"), "train_range": p.get("train_range")}


def _check_resumable(d: dict, config: TrainConfig, joints: list[str], pre: Preprocess, out_path: Path) -> None:
    """Refuse to resume checkpoint ``d`` when it was trained on other inputs or labels than this run's.

    The data are loaded with this run's input settings and labelled in this data set's joint
    order: a checkpoint trained otherwise would resume on inputs or labels it never saw."""
    def zones_of(z):  # as check_zones gives them, for comparing what the labels were
        return {n: [list(x) for x in zs] for n, zs in check_zones(z or {}, joints).items()}

    for what, theirs, ours in (("joints", list(d["joints"]), joints),
                               ("input settings", Preprocess.from_dict(d["preprocess"]).to_dict(), pre.to_dict()),
                               ("model options", dict(d.get("model_options") or {}), dict(config.model_options)),
                               ("slack zones", zones_of((d.get("config") or {}).get("slack")), zones_of(config.slack))):
        if theirs != ours:
            raise TrainError(f"--resume: {out_path} was trained with {what} {theirs}, the run asks for {ours}: "
                             "resume with the same options, or train afresh into another --out")


def _check_recipe(config: TrainConfig, val_idx: list[int]) -> None:
    """Refuse a recipe whose options contradict each other (one line naming the option)."""
    if config.forward_sigma not in FORWARD_SIGMA:
        raise TrainError(f"forward_sigma {config.forward_sigma!r}: choose one of {', '.join(FORWARD_SIGMA)}")
    if config.forward_correction not in FORWARD_CORRECTIONS:
        raise TrainError(f"forward_correction {config.forward_correction!r}: choose one of "
                         f"{', '.join(FORWARD_CORRECTIONS)}")
    if config.exposure and not (math.isfinite(config.exposure) and config.exposure > 1):
        raise TrainError(f"--exposure {config.exposure:g}: give the largest exposure change as a power > 1 (e.g. 6), or 0 for none")
    if not 0.0 <= config.exposure_p <= 1.0:
        raise TrainError(f"--exposure-p {config.exposure_p:g}: give a probability in [0, 1]")
    if config.labels not in ("label", "true"):
        raise TrainError(f"labels {config.labels!r}: use 'label' (commanded) or 'true'")
    if config.value_loss not in ("mse", "beta_nll"):
        raise TrainError(f"--value-loss {config.value_loss!r}: use 'mse' or 'beta_nll'")
    if config.value_map and (not val_idx or config.forward_block):
        raise TrainError("--value-map is fitted on a validation set: give --val-range (held-out frames with "
                         "true labels) and no --forward-block")
    if config.slack and not config.value_map:
        raise TrainError("--slack trains on the visible coordinate; the value map maps it back to the joint: "
                         "give --value-map KNOTS (e.g. 20) and a --val-range")


def _load_data(ds, config: TrainConfig, train_idx: list[int], val_idx: list[int], pre: Preprocess,
               progress: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """``(Y, Yv, X, Xv, exposed)``: the labels (rad, [N,J]) of the training and validation samples
    (``config.labels``: commanded or true), their inputs (uint8 [N,H,W,3], as ``pre`` makes them)
    and the training samples' exposure copies ([2,N,H,W,3]; None without ``config.exposure``)."""
    labels = ds.labels(true=config.labels == "true")
    used = np.concatenate([labels[train_idx], labels[val_idx]]) if val_idx else labels[train_idx]
    if not np.isfinite(used).all():
        raise TrainError(f"the data set {getattr(ds, 'root', '')} has no {config.labels} values for some samples "
                         "(true values exist only in simulation): train with labels='label'")
    Y = labels[train_idx]
    Yv = labels[val_idx] if val_idx else np.zeros((0, len(ds.joints)))
    if config.exposure:
        X, exposed = exposed_inputs(ds, train_idx, pre, config.exposure, config.seed, progress)
    else:
        X, exposed = load_inputs(ds, train_idx, pre, progress), None
    Xv = load_inputs(ds, val_idx, pre, progress)
    return Y, Yv, X, Xv, exposed


def _provenance(ds, train_idx: list[int], val_idx: list[int], Y: np.ndarray, joints: list[str]) -> dict:
    """Where a checkpoint came from: the data set, the sample ranges, the label ranges (rad), the version."""
    return {"dataset": str(getattr(ds, "root", "")), "dataset_name": Path(str(getattr(ds, "root", ""))).name,
            "dataset_meta": {k: v for k, v in (getattr(ds, "meta", {}) or {}).items()
                             if isinstance(v, (str, int, float, list))},
            "train_range": index_ranges(train_idx), "val_range": index_ranges(val_idx),
            "label_ranges": {j: [float(Y[:, k].min()), float(Y[:, k].max())] for k, j in enumerate(joints)},
            "software_version": _version(), "adapted_on": []}


def _pack(model: JointNet, config: TrainConfig, pre: Preprocess, joints: list[str], provenance: dict,
          history: list[dict], calibration: dict, train_state: dict | None = None) -> dict:
    """The checkpoint dictionary of ``model`` as it stands (see :mod:`i2j.sensor.checkpoint`)."""
    d = {"arch": config.arch, "model_options": dict(config.model_options),
         "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
         "preprocess": pre.to_dict(), "joints": joints, "config": config.to_dict(),
         "calibration": calibration, "history": history, "provenance": provenance}
    if train_state is not None:
        d["train_state"] = train_state
    return d


def _calibrate_on_validation(model, pre, X, Y, Xv, Yv, val_idx, joints, zones, config, provenance) -> dict:
    """The calibration of ``model`` fitted on the validation samples ``Xv``/``Yv``: the value maps
    and slack read-outs (``config.value_map``), then σ's scale of the corrected readings.
    A joint held constant over the validation set calibrates σ on its training residuals instead."""
    v, s = predict_arrays(model, pre, Xv)
    flat = [j for j in range(len(joints)) if flat_block(Yv[:, j], Y[:, j])]
    maps, slack_cal = (_fit_readout_maps(v, s, Y, Yv, val_idx, joints, zones, flat, config.value_map)
                       if config.value_map else ({}, {}))
    calibration = calibrate(v, s, Yv, joints, on=f"validation {index_ranges(val_idx)}", bins=config.sigma_bins)
    for j, m in maps.items():
        calibration[joints[j]]["value_map"] = m
    for j, c in slack_cal.items():
        calibration[joints[j]]["slack"] = c
    if flat:  # a joint held constant over the validation set cannot calibrate its σ there
        vt, st = predict_arrays(model, pre, X)
        for j in flat:
            on = "training residuals (in-sample: optimistic)"
            msg = (f"joint {joints[j]}: its labels barely vary in the validation set {index_ranges(val_idx)}: "
                   f"σ scale from {on}")
            warnings.warn(msg, stacklevel=3)
            provenance.setdefault("warnings", []).append(msg)
            calibration[joints[j]] = dict(calibrate(vt[:, [j]], st[:, [j]], Y[:, [j]], [joints[j]], on=on)[joints[j]],
                                          val_flat=True, val_mae=calibration[joints[j]]["mae"])
    return calibration


def _fit_readout_maps(v, s, Y, Yv, val_idx, joints, zones, flat, knots) -> tuple[dict, dict]:
    """Fit each joint's value map (``knots`` knots) or, for a joint with slack ``zones``, its slack
    read-out, on the validation readings ``v``/``s`` [N,J] (rad) against ``Yv``; corrects ``v``
    and ``s`` in place as the sensor will serve them → ``(maps, slack)`` by joint index."""
    maps, slack_cal = {}, {}
    for j in range(len(joints)):
        if j in flat and joints[j] in zones:
            raise TrainError(f"--slack {joints[j]}: its labels barely vary in the validation set "
                             f"{index_ranges(val_idx)}, so the way back from the visible coordinate cannot be "
                             "fitted there: give a --val-range that spans the joint's range")
        if j in flat:
            continue
        if joints[j] in zones:
            slack_cal[j] = fit_slack(v[:, j], s[:, j], Yv[:, j], zones[joints[j]], Y[:, j], knots)
            v[:, j], s[:, j] = serve_slack(v[:, j], s[:, j], slack_cal[j])
            continue
        maps[j] = fit_value_map(v[:, j], Yv[:, j], knots)
        v[:, j] = apply_value_map(v[:, j], np.asarray(maps[j]["x"]), np.asarray(maps[j]["y"]))
    return maps, slack_cal


def _fit_model(model, pre, X, Y, config, val=None, progress=True, state=None, on_epoch=None, stop_after=None,
               exposed=None):
    """:func:`fit` for one model; for an ensemble, each member on its own, seeded apart."""
    from i2j.sensor.models.ensemble import EnsembleJoints

    if not isinstance(model, EnsembleJoints):
        return fit(model, pre, X, Y, config, val=val, progress=progress, state=state, on_epoch=on_epoch,
                   stop_after=stop_after, exposed=exposed)
    history = []
    for i, member in enumerate(model.members):
        h = fit(member, pre, X, Y, replace(config, seed=config.seed + 1000 * i), val=val, progress=progress,
                stop_after=stop_after, exposed=exposed)
        history += [dict(e, member=i) for e in h]
    model.set_output_affine(np.zeros(model.n_joints), np.ones(model.n_joints))
    return history


#: A block whose labels of one joint spread less than this fraction of the joint's training spread
#: (or less than SIGMA_FLOOR_RAD) cannot show a drift line or a σ scale for that joint: a constant
#: label is trivially "read", its residuals say nothing about other set-points (the real
#: photographs hold joint a constant over their whole last 400 samples).
FLAT_BLOCK_FRACTION = 0.1
#: σ never goes below this fraction of the median |error| of the final model on its own training
#: samples (an in-sample, optimistic error: a reading cannot honestly claim to be better than that).
SIGMA_FLOOR_FRACTION = 0.5


def flat_block(block: np.ndarray, train: np.ndarray) -> bool:
    """True where the labels ``block [n]`` (rad) barely vary against ``train [N]`` (see FLAT_BLOCK_FRACTION)."""
    spread = float(np.std(block)) if len(block) else 0.0
    return spread < max(FLAT_BLOCK_FRACTION * float(np.std(train)), SIGMA_FLOOR_RAD)


def _apply_sigma_floor(model, pre, X, Y, joints, calibration: dict) -> None:
    """Store each joint's σ floor (rad) in ``calibration``: see SIGMA_FLOOR_RAD, SIGMA_FLOOR_FRACTION.
    The errors are those of the readings as the sensor serves them (:class:`ReadOut`)."""
    v, s = predict_arrays(model, pre, X)
    for name in joints:
        calibration.setdefault(name, {"sigma_scale": 1.0})
    if len(v):
        v, _ = ReadOut(calibration, joints)(v, s)
    for j, name in enumerate(joints):
        c = calibration[name]
        med = float(np.median(np.abs(v[:, j] - Y[:, j]))) if len(v) else 0.0
        c["sigma_floor"] = max(SIGMA_FLOOR_RAD, SIGMA_FLOOR_FRACTION * med)
        c["train_median_abs_err"] = med


#: How the σ scale of a forward split is fitted (``TrainConfig.forward_sigma``). Every method scores
#: the *corrected* reading ``a + k·predicted`` with σ ``k·σ_net`` — what the sensor serves, the
#: line's gain counted once — and they differ in where the line comes from:
#: ``next``: from the block before (a model trained without the newest two blocks, scored on the
#: second newest), applied to the forward model on the newest block: the line is judged on a block
#: it never saw, so σ includes how far the drift line itself misses the next block;
#: ``cross``: from the other half of the newest block (no extra training; the halves are closer in
#: time than the next block is, so still somewhat optimistic);
#: ``in-sample``: from the residuals it is scored on (optimistic: the line's error is not in σ).
FORWARD_SIGMA = ("next", "cross", "in-sample")
#: The drift models a forward split can fit (``TrainConfig.forward_correction``).
FORWARD_CORRECTIONS = ("line", "sides")


class _Drift:
    """One joint's drift over one block: a line ``a + k·v`` or sides (an offset each side of a split).

    ``apply(v)`` corrects readings [N] (rad); ``k`` is the factor it puts on σ (the line's gain;
    1 for sides: offsets do not stretch the reading). Without ``pred``/``truth``: the identity."""

    def __init__(self, kind: str, pred: np.ndarray | None = None, truth: np.ndarray | None = None) -> None:
        self.a, self.k, self.fit = 0.0, 1.0, None
        if kind == "line" and pred is not None:
            self.a, self.k = _drift_line(pred, truth)
        elif kind == "sides":
            # at least a tenth of the block a side: a split at the very end is no tendon's drift
            self.fit = ({"x": [0.0, 1.0], "y": [0.0, 1.0], "below": 0.0, "above": 0.0} if pred is None else
                        fit_sides(pred, truth, prior=1.0, min_side=max(3, len(pred) // 10)) or fit_offset(pred, truth, 1.0))

    def apply(self, v: np.ndarray) -> np.ndarray:
        return self.a + self.k * np.asarray(v, float) if self.fit is None else apply_sides(v, self.fit)

    def record(self, prefix: str = "") -> dict:
        """The parameters, for the checkpoint's calibration."""
        if self.fit is None:
            return {f"{prefix}drift_gain": self.k, f"{prefix}drift_offset": self.a}
        return {f"{prefix}drift_below": self.fit["below"], f"{prefix}drift_above": self.fit["above"],
                f"{prefix}drift_split": list(self.fit["x"])}


def _drift_line(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """``(a, k)`` of ``truth ≈ a + k·pred`` (rad) over one block, for one joint."""
    # the drift of one block is a modest change of gain: a weak prior towards the identity
    # and bounds keep a degenerate forward split (few samples, flat predictions) harmless
    a, k = fit_affine(pred, truth, prior=1.0)
    return float(a), float(np.clip(k, 0.5, 2.0))


def _forward_predict(pre, X, Y, config, joints, stop, block, progress, exposed=None):
    """A model of ``config`` trained on samples ``[:stop]`` (and their exposure copies ``exposed``
    [2, N, H, W, 3], or None) → its (values, raw σ) on ``X[block]``."""
    torch.manual_seed(config.seed)
    fwd = build_model(config.arch, len(joints), pre, **config.model_options)
    _fit_model(fwd, pre, X[:stop], Y[:stop], replace(config, forward_block=0), progress=progress,
               exposed=None if exposed is None else exposed[:, :stop])
    return predict_arrays(fwd, pre, X[block])


def _forward_correct(model, pre, X, Y, config, joints, fb, progress, provenance, train_idx, val=None,
                     exposed=None) -> dict:
    """Fit the one-block drift on a forward split and apply it to ``model`` (see ``forward_block``).

    The drift fitted on the newest block (by a model trained without it) is applied to
    ``model``: a line ``true ≈ a + k·predicted`` folded into its output map, or sides
    (``config.forward_correction``) stored as the joint's value map; σ's scale is fitted per ``config.forward_sigma``
    (:data:`FORWARD_SIGMA`) so that 2σ of the served σ holds 94 % of the corrected residuals.
    A joint whose labels barely vary in the forward block (:func:`flat_block`) keeps the identity
    (no drift line) and takes its σ scale from the validation set, or else from the final model's
    training residuals (in-sample, optimistic); a warning and ``provenance["warnings"]`` say so.
    """
    method = _forward_method(config.forward_sigma, len(X), fb, provenance)
    split = _ForwardSplit(pre, X, Y, config, joints, fb, train_idx, method == "next", progress, exposed)
    off = model.out_offset.numpy().astype(float).copy()
    sc = model.out_scale.numpy().astype(float).copy()
    cal = {}
    Xv, Yv, val_idx = val if val is not None else (np.zeros((0,)), np.zeros((0, len(joints))), [])
    residuals = {}  # "val" / "train": the final model's (values, σ, labels, description), computed once

    def fallback(j):
        key = "val" if len(Xv) and not flat_block(Yv[:, j], Y[:, j]) else "train"
        if key not in residuals:
            residuals[key] = (predict_arrays(model, pre, Xv) + (Yv, f"validation {index_ranges(val_idx)}") if key == "val"
                              else predict_arrays(model, pre, X) + (Y, "training residuals (in-sample: optimistic)"))
        return residuals[key]

    for j, name in enumerate(joints):
        if flat_block(split.yf[:, j], Y[:, j]):
            cal[name] = split.flat_joint(j, name, *fallback(j), provenance)
            continue
        cal[name], drift = split.drift_joint(j, name, config.forward_correction, method)
        if drift.fit is None:
            off[j], sc[j] = drift.a + drift.k * off[j], drift.k * sc[j]
        else:
            cal[name]["value_map"] = {"x": list(drift.fit["x"]), "y": list(drift.fit["y"])}
    model.set_output_affine(off, sc)
    provenance["forward_block"] = split.block
    provenance["forward_sigma"] = method
    return cal


def _forward_method(method: str, n: int, fb: int, provenance: dict) -> str:
    """``method`` of fitting σ, or 'cross' where 'next' lacks the 3 forward blocks of ``fb`` samples it
    needs among ``n`` (a warning and ``provenance["warnings"]`` say so)."""
    if method == "next" and n < 3 * fb:
        msg = (f"forward_sigma 'next' needs 3 forward blocks of {fb} training samples, there are {n}: "
               "σ from the block's two halves cross-fitted ('cross') instead")
        warnings.warn(msg, stacklevel=3)
        provenance.setdefault("warnings", []).append(msg)
        method = "cross"
    return method


class _ForwardSplit:
    """The forward split's readings: ``vf``/``sf`` [fb,J] (values, raw σ; rad) of a model trained
    without the newest block ``fb`` samples, on that block (labels ``yf``); with ``with_prev``
    also ``vp`` on the block before (labels ``yp``) from a model trained without both. Those
    models train on the same exposure copies ``exposed`` as the final one (or None)."""

    def __init__(self, pre, X, Y, config, joints, fb, train_idx, with_prev: bool, progress: bool,
                 exposed=None) -> None:
        n = len(X)
        self.fb, self.Y = fb, Y
        self.block = index_ranges(train_idx[-fb:])
        if progress:
            print(f"forward split: training without the newest {fb} samples, scoring on them", file=sys.stderr)
        self.vf, self.sf = _forward_predict(pre, X, Y, config, joints, n - fb, slice(n - fb, n), progress, exposed)
        self.yf = Y[-fb:]
        self.prev = self.vp = self.yp = None
        if with_prev:
            self.prev = index_ranges(train_idx[-2 * fb:-fb])
            if progress:
                print(f"forward split 2: training without the newest {2 * fb} samples, its drift line on {self.prev} "
                      f"judged on {self.block}", file=sys.stderr)
            self.vp, _ = _forward_predict(pre, X, Y, config, joints, n - 2 * fb, slice(n - 2 * fb, n - fb), progress,
                                          exposed)
            self.yp = Y[-2 * fb:-fb]

    def flat_joint(self, j, name, v, s_, y, on, provenance) -> dict:
        """Joint ``j``'s calibration where its labels barely vary in the forward block: no drift
        (identity gain), σ scale from the final model's readings ``v``/``s_`` against ``y`` (``on``)."""
        vf, yf = self.vf, self.yf
        c = calibrate(v[:, [j]], s_[:, [j]], y[:, [j]], [name], on=on)[name]
        msg = (f"joint {name}: its labels barely vary in the forward block {self.block} (spread "
               f"{float(np.std(yf[:, j])):.3g} rad): no drift line (identity gain), σ scale from {on}")
        warnings.warn(msg, stacklevel=3)
        provenance.setdefault("warnings", []).append(msg)
        return dict(c, drift_gain=1.0, drift_offset=0.0, forward_flat=True,
                    forward_mae=float(np.abs(vf[:, j] - yf[:, j]).mean()))

    def scored(self, j: int, kind: str, drift: _Drift) -> tuple[dict, dict]:
        """Per σ method, the corrected readings of the block and the gain on σ for each sample
        (from a drift fitted elsewhere) → ``(scored, extra)``, extra: what the block before showed."""
        vf, yf, fb = self.vf, self.yf, self.fb
        extra: dict = {}
        scored = {"in-sample": (drift.apply(vf[:, j]), np.full(fb, drift.k))}
        cv, cg = np.empty(fb), np.empty(fb)
        halves = (np.arange(fb) < fb // 2, np.arange(fb) >= fb // 2)
        for fit_on, score in (halves, halves[::-1]):
            d_half = _Drift(kind, vf[fit_on, j], yf[fit_on, j])
            cv[score], cg[score] = d_half.apply(vf[score, j]), d_half.k
        scored["cross"] = (cv, cg)
        if self.vp is not None:
            vp, yp = self.vp, self.yp
            if flat_block(yp[:, j], self.Y[:, j]):  # the block before shows no drift: judge the identity
                d_prev = _Drift(kind)
                extra["prev_flat"] = True
            else:
                d_prev = _Drift(kind, vp[:, j], yp[:, j])
            scored["next"] = (d_prev.apply(vf[:, j]), np.full(fb, d_prev.k))
            extra.update(prev_block=self.prev, **d_prev.record("prev_"),
                         prev_mae_uncorrected=float(np.abs(vp[:, j] - yp[:, j]).mean()))
        return scored, extra

    def drift_joint(self, j: int, name: str, kind: str, method: str) -> tuple[dict, _Drift]:
        """Joint ``j``'s drift (``kind``) fitted on the block and its calibration, σ by ``method``."""
        vf, sf, yf, block = self.vf, self.sf, self.yf, self.block
        drift = _Drift(kind, vf[:, j], yf[:, j])
        scored, extra = self.scored(j, kind, drift)
        what = "line" if kind == "line" else "sides correction"
        on = {"in-sample": (f"forward split: trained without samples {block}, scored on them after the {what} "
                            "fitted on the same residuals (in-sample: optimistic about the next block)"),
              "cross": (f"forward split: trained without samples {block}, scored on them, each half after the "
                        f"{what} fitted on the other half (cross-fitted)"),
              "next": (f"forward split: trained without samples {block}, scored on them after the drift {what} of "
                       f"the block before ({extra.get('prev_block')}, from a model trained without it): out of "
                       "sample for the drift")}
        # σ of the corrected reading is gain·σ_net (a line's gain is folded into the output map,
        # which scales σ too; sides only shift): calibrate exactly that, so the served σ is the calibrated one
        fitted = {m: calibrate(cv_[:, None], (cg_ * sf[:, j])[:, None], yf[:, [j]], [name], on=on[m])[name]
                  for m, (cv_, cg_) in scored.items()}
        return dict(fitted[method], sigma_method=method, drift_correction=kind, **drift.record(),
                    forward_mae=float(np.abs(vf[:, j] - yf[:, j]).mean()),
                    mae_corrected=float(np.abs(drift.apply(vf[:, j]) - yf[:, j]).mean()),
                    # the other methods' scales on the same block, for comparison only (not applied)
                    sigma_scale_by_method={m: c["sigma_scale"] for m, c in fitted.items()}, **extra), drift


def _version() -> str:
    from i2j import __version__

    return __version__
