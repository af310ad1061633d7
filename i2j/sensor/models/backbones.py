"""The paper's comparison backbones (DenseNet121/201, InceptionV3, EfficientNetB0, MobileNet).

They come from torchvision, which is optional: when it is not installed, asking for one raises
:class:`ArchitectureError` with what to install. Each backbone's classifier is replaced by one
linear layer giving a value and a log σ per joint (as the paper replaced the top of each).
Weights start random unless the user passes a local torchvision weights file (never downloaded).
"""

from __future__ import annotations

import importlib

import torch
from torch import nn

from i2j.errors import ArchitectureError
from i2j.sensor.architectures import BACKBONES
from i2j.sensor.models.base import JointNet


def torchvision_available() -> bool:
    try:
        importlib.import_module("torchvision")
        return True
    except Exception:
        return False


def _last_linear_in(mod: nn.Module) -> int:
    if isinstance(mod, nn.Linear):
        return mod.in_features
    lin = [m for m in mod.modules() if isinstance(m, nn.Linear)]
    return lin[-1].in_features


class BackboneJoints(JointNet):
    """A torchvision backbone with its classifier swapped for Linear(·, 2·J)."""

    def __init__(self, arch: str, n_joints: int, input_size: tuple[int, int] | None = None) -> None:
        super().__init__()
        if arch not in BACKBONES:
            raise ArchitectureError(f"unknown backbone {arch!r}: choose one of {sorted(BACKBONES)}")
        try:
            tvm = importlib.import_module("torchvision.models")
        except Exception as e:
            raise ArchitectureError(
                f"--arch {arch} needs torchvision, which is not installed here ({type(e).__name__}: {e}); "
                "install a torchvision built for this torch version, or use --arch fast or --arch vgg16"
            ) from None
        self.arch = arch
        self._init_output(n_joints)
        builder, attr, _ = BACKBONES[arch]
        kw = {"weights": None}
        if arch == "inception_v3":
            kw.update(aux_logits=False, init_weights=True)
        self.backbone = getattr(tvm, builder)(**kw)
        feat = _last_linear_in(getattr(self.backbone, attr))
        setattr(self.backbone, attr, nn.Identity())
        self.head = nn.Linear(feat, 2 * n_joints)

    def embedding(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone(x)

    def forward(self, x):
        return self._output(self.head(self.embedding(x)))

    def backbone_parameters(self):
        return list(self.backbone.parameters())

    def head_parameters(self):
        return list(self.head.parameters())
