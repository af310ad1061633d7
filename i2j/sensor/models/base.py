"""What every i2j model shares: outputs in radians through a per-joint affine map.

The network's raw outputs are normalised (about zero mean, unit spread); the buffers
``out_offset`` and ``out_scale`` [J] turn them into radians — set from the training labels,
and refitted by session adaptation (the real rig's drift is mostly a change of gain, DESIGN.md).
They live in the state dict, so a checkpoint carries them.
"""

from __future__ import annotations

import torch
from torch import nn


class JointNet(nn.Module):
    """Base: subclasses compute ``z [N, 2J]`` and call :meth:`_output`."""

    arch = "?"

    def _init_output(self, n_joints: int) -> None:
        self.n_joints = n_joints
        self.register_buffer("out_offset", torch.zeros(n_joints))
        self.register_buffer("out_scale", torch.ones(n_joints))

    def set_output_affine(self, offset, scale) -> None:
        """Raw output z maps to ``offset + scale * z`` rad (σ scales with ``|scale|``)."""
        with torch.no_grad():
            self.out_offset.copy_(torch.as_tensor(offset, dtype=torch.float32))
            self.out_scale.copy_(torch.as_tensor(scale, dtype=torch.float32))

    def _output(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        j = self.n_joints
        value = z[:, :j] * self.out_scale + self.out_offset
        log_sigma = z[:, j:] + torch.log(self.out_scale.abs())
        return value, log_sigma

    def embedding(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - overridden
        raise NotImplementedError

    def backbone_parameters(self):  # pragma: no cover - overridden
        raise NotImplementedError

    def head_parameters(self):  # pragma: no cover - overridden
        raise NotImplementedError
