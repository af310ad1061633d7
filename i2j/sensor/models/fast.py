"""The real-time default: a small CNN for one fixed camera, value and σ per joint.

Designed for this task, not for ImageNet: the joint is read off the *shape and position* of the
supportive arm, so the network keeps a coarse spatial map (no global pooling) and flattens it
into a small head; four stride-2 stages of 3×3 convolutions with batch norm take a 128×96 crop
to 64×6×8 in about 20 MFLOP, a few milliseconds on two CPU cores. The head gives per joint a
value (rad) and a log σ, trained with a Gaussian negative log-likelihood on the detached value
(so the uncertainty learns where the image is ambiguous — tendon slack — without pulling the
value away from the data).
"""

from __future__ import annotations

import torch
from torch import nn

from i2j.sensor.models.base import JointNet


def _stage(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
    )


class FastJoints(JointNet):
    """Four stride-2 stages → flatten → Linear(·, hidden) → ReLU → Linear(hidden, 2·J).

    Args:
        n_joints: J.
        input_size: (width, height), pixels; each must be divisible by 16.
        widths: channels of the four stages.
        hidden: width of the head's hidden layer.
        dropout: dropout before the output layer (training only).

    ``forward(x [N,3,H,W] float)`` → ``(value [N,J] rad, log_sigma [N,J])``.
    """

    arch = "fast"

    def __init__(self, n_joints: int, input_size: tuple[int, int] = (128, 96),
                 widths: tuple[int, ...] = (16, 32, 48, 64), hidden: int = 128, dropout: float = 0.2) -> None:
        super().__init__()
        w, h = input_size
        if w % 16 or h % 16:
            raise ValueError(f"fast: input size {w}x{h} must be divisible by 16")
        self._init_output(n_joints)
        chans = (3,) + tuple(widths)
        self.features = nn.Sequential(*[_stage(a, b) for a, b in zip(chans[:-1], chans[1:])])
        flat = widths[-1] * (h // 16) * (w // 16)
        self.embed = nn.Sequential(nn.Flatten(), nn.Linear(flat, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.head = nn.Linear(hidden, 2 * n_joints)
        nn.init.normal_(self.head.weight, std=1e-2)
        nn.init.zeros_(self.head.bias)

    def embedding(self, x: torch.Tensor) -> torch.Tensor:
        """The head's input [N, hidden]: what adaptation and feature-space neighbours work on."""
        return self.embed(self.features(x))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._output(self.head(self.embedding(x)))

    def backbone_parameters(self):
        return list(self.features.parameters())

    def head_parameters(self):
        return list(self.embed.parameters()) + list(self.head.parameters())
