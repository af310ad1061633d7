"""A small deep ensemble: K independently seeded copies of one model, averaged.

The value is the members' mean; σ is their spread (``sigma="spread"``, the default) or the spread
and the members' own σ together (``"both"``). On the real photographs the spread of three
``fast`` members, scaled on a forward split, held 96 % of the next block's errors inside 2σ
where the members' own NLL σ held 74 % (docs/sensor.md): members disagree where the picture is
new to them, which is what a drifting rig produces.
"""

from __future__ import annotations

import torch
from torch import nn

from i2j.sensor.models.base import JointNet
from i2j.sensor.models.fast import FastJoints


class EnsembleJoints(JointNet):
    """``members`` copies of :class:`FastJoints`; ``forward`` → (mean value, log σ) per joint."""

    arch = "fast_ensemble"

    def __init__(self, n_joints: int, input_size: tuple[int, int] = (128, 96), members: int = 3,
                 sigma: str = "spread", **fast_options) -> None:
        super().__init__()
        if members < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {members}")
        if sigma not in ("spread", "both"):
            raise ValueError(f"sigma {sigma!r}: use 'spread' or 'both'")
        self.sigma_mode = sigma
        self._init_output(n_joints)
        self.members = nn.ModuleList(FastJoints(n_joints, input_size, **fast_options) for _ in range(members))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        outs = [m(x) for m in self.members]
        vs = torch.stack([o[0] for o in outs])
        mean = vs.mean(0)
        var = vs.var(0, unbiased=True)
        if self.sigma_mode == "both":
            var = var + torch.stack([torch.exp(2 * o[1]) for o in outs]).mean(0)
        # a floor of 1 mrad keeps σ > 0 where the members happen to agree exactly
        log_sigma = 0.5 * torch.log(var + 1e-6) + torch.log(self.out_scale.abs())
        return mean * self.out_scale + self.out_offset, log_sigma

    def embedding(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([m.embedding(x) for m in self.members], 1)

    def backbone_parameters(self):
        return [p for m in self.members for p in m.backbone_parameters()]

    def head_parameters(self):
        return [p for m in self.members for p in m.head_parameters()]
