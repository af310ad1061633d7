"""The paper's network: VGG-16 with its last convolution block removed, flatten, a linear output.

Layout and parameter names follow torchvision's ``vgg16`` (``features.N.weight`` /
``features.N.bias``), so an ImageNet weights file in torchvision's layout that the user has on
disk loads with :func:`load_imagenet_features` (keys and shapes are checked; nothing is ever
downloaded). Only blocks 1–4 (``features.0`` … ``features.23``) are kept; their output at the
paper's 300×300 input is 512×18×18, flattened into one linear layer that gives, per joint, a
value (rad) and a log σ (the σ half is the one addition to the paper: every i2j model reports
its uncertainty).
"""

from __future__ import annotations

import os

import torch
from torch import nn

from i2j.errors import CheckpointError
from i2j.sensor.models.base import JointNet

# torchvision's vgg16 configuration "D"; "M" is a 2×2 max-pool.
CFG_D = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]
BLOCKS_1_TO_4 = CFG_D[: CFG_D.index("M", 10) + 1]  # up to and including the fourth pool

# (name, shape) of every parameter kept from torchvision's vgg16, in torchvision's order.
TORCHVISION_FEATURES: list[tuple[str, tuple[int, ...]]] = []


def _make_features(cfg: list) -> nn.Sequential:
    layers: list[nn.Module] = []
    c = 3
    for v in cfg:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(c, v, kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            c = v
    return nn.Sequential(*layers)


def _feature_table() -> list[tuple[str, tuple[int, ...]]]:
    out = []
    for i, m in enumerate(_make_features(BLOCKS_1_TO_4)):
        if isinstance(m, nn.Conv2d):
            out.append((f"features.{i}.weight", tuple(m.weight.shape)))
            out.append((f"features.{i}.bias", tuple(m.bias.shape)))
    return out


TORCHVISION_FEATURES = _feature_table()


def _pooled(n: int, pools: int = 4) -> int:
    for _ in range(pools):
        n //= 2
    return n


class VGG16Joints(JointNet):
    """VGG-16 blocks 1–4 → flatten → Linear(512·h'·w', 2·J).

    Args:
        n_joints: J.
        input_size: (width, height) of the input, pixels (the paper: 300×300).

    ``forward(x [N,3,H,W] float)`` → ``(value [N,J] rad, log_sigma [N,J])``.
    """

    arch = "vgg16"

    def __init__(self, n_joints: int, input_size: tuple[int, int] = (300, 300)) -> None:
        super().__init__()
        self._init_output(n_joints)
        self.features = _make_features(BLOCKS_1_TO_4)
        w, h = input_size
        self.flat = 512 * _pooled(h) * _pooled(w)
        self.head = nn.Linear(self.flat, 2 * n_joints)
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._output(self.head(self.embedding(x)))

    def embedding(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.features(x), 1)

    def backbone_parameters(self):
        """The convolutions: frozen in the paper's transfer stage."""
        return self.features.parameters()

    def head_parameters(self):
        return self.head.parameters()


def load_imagenet_features(model: VGG16Joints, path: str | os.PathLike) -> list[str]:
    """Copy a torchvision-layout VGG-16 weights file's convolutions (blocks 1–4) into ``model``.

    Accepts a plain state dict (``vgg16-397923af.pth``) or a dict holding one under
    ``state_dict``/``model``. Checks every expected key and shape; refuses the file with a
    :class:`CheckpointError` naming what is missing or wrong. Returns the keys loaded.
    """
    if not os.path.isfile(path):
        raise CheckpointError(f"weights file {path} does not exist: pass a local VGG-16 ImageNet file "
                              "in torchvision's layout (vgg16-397923af.pth); nothing is downloaded")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path} is not a torch weights file ({type(e).__name__}: {e})") from None
    if isinstance(sd, dict) and not any(str(k).startswith("features.") for k in sd):
        for key in ("state_dict", "model"):
            if isinstance(sd.get(key), dict):
                sd = sd[key]
                break
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path} holds a {type(sd).__name__}, not a state dict of VGG-16 weights")
    sd = {k[len("module."):] if str(k).startswith("module.") else k: v for k, v in sd.items()}
    missing = [k for k, _ in TORCHVISION_FEATURES if k not in sd]
    if missing:
        raise CheckpointError(f"{path} is not a torchvision VGG-16 weights file: {len(missing)} of "
                              f"{len(TORCHVISION_FEATURES)} expected keys are missing (first: {missing[0]})")
    wrong = [(k, tuple(sd[k].shape), s) for k, s in TORCHVISION_FEATURES if tuple(sd[k].shape) != s]
    if wrong:
        k, got, want = wrong[0]
        raise CheckpointError(f"{path} does not fit VGG-16: {k} has shape {got}, expected {want} "
                              f"({len(wrong)} tensors differ)")
    with torch.no_grad():
        own = dict(model.named_parameters())
        for k, _ in TORCHVISION_FEATURES:
            own[k].copy_(sd[k].to(own[k].dtype))
    return [k for k, _ in TORCHVISION_FEATURES]
