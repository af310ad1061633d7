"""The image-to-joint networks, built by architecture name.

Every model maps ``x [N, 3, H, W]`` (float, after :mod:`i2j.sensor.preprocess`) to
``(value [N, J] rad, log_sigma [N, J])``.

- ``fast``: the real-time default (:mod:`i2j.sensor.models.fast`).
- ``fast_ensemble``: K seeded ``fast`` members, σ from their spread (:mod:`i2j.sensor.models.ensemble`).
- ``vgg16``: the paper's modified VGG-16 (:mod:`i2j.sensor.models.vgg16`).
- ``densenet121``, ``densenet201``, ``inception_v3``, ``efficientnet_b0``, ``mobilenet_v2``: the
  paper's comparison backbones, through torchvision when it is installed (:mod:`i2j.sensor.models.backbones`).
"""

from __future__ import annotations

from i2j.sensor.architectures import ALIASES, ARCHITECTURES, BACKBONES, canonical_arch
from i2j.sensor.models.backbones import BackboneJoints
from i2j.sensor.models.base import JointNet
from i2j.sensor.models.ensemble import EnsembleJoints
from i2j.sensor.models.fast import FastJoints
from i2j.sensor.models.vgg16 import VGG16Joints
from i2j.sensor.preprocess import Preprocess

def default_preprocess(arch: str) -> Preprocess:
    """The input settings an architecture is trained with unless told otherwise."""
    arch = canonical_arch(arch)
    if arch in ("fast", "fast_ensemble"):
        return Preprocess(128, 96, "area", None, "bgr")
    if arch == "vgg16":
        return Preprocess(300, 300, "nearest", None, "rgb")  # the paper's
    w, h = BACKBONES[arch][2]
    return Preprocess(w, h, "nearest", None, "rgb")


def build_model(arch: str, n_joints: int, preprocess: Preprocess | None = None, **options) -> JointNet:
    """A fresh model of ``arch`` for ``n_joints`` joints at ``preprocess``'s input size."""
    arch = canonical_arch(arch)
    pre = preprocess or default_preprocess(arch)
    size = (pre.width, pre.height)
    if arch == "fast":
        return FastJoints(n_joints, size, **options)
    if arch == "fast_ensemble":
        return EnsembleJoints(n_joints, size, **options)
    if arch == "vgg16":
        return VGG16Joints(n_joints, size, **options)
    return BackboneJoints(arch, n_joints, size, **options)


__all__ = ["ALIASES", "ARCHITECTURES", "BACKBONES", "build_model", "canonical_arch", "default_preprocess", "JointNet",
           "FastJoints", "EnsembleJoints", "VGG16Joints", "BackboneJoints"]
