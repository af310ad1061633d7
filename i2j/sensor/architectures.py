"""The architectures' names, torch-free: what a cached sensor (:mod:`i2j.sensor.exported`) and the
command line check a name against without building a model (:mod:`i2j.sensor.models` builds them).
"""

from __future__ import annotations

from i2j.errors import ArchitectureError

# backbone name → (torchvision builder, attribute holding the classifier, the paper's input size)
BACKBONES = {
    "densenet121": ("densenet121", "classifier", (224, 224)),
    "densenet201": ("densenet201", "classifier", (224, 224)),
    "inception_v3": ("inception_v3", "fc", (299, 299)),
    "efficientnet_b0": ("efficientnet_b0", "classifier", (224, 224)),
    "mobilenet_v2": ("mobilenet_v2", "classifier", (224, 224)),
}
ARCHITECTURES = ("fast", "fast_ensemble", "vgg16") + tuple(BACKBONES)
# The paper calls MobileNet what torchvision ships as mobilenet_v2 (v1 is not in torchvision).
ALIASES = {"mobilenet": "mobilenet_v2", "inceptionv3": "inception_v3", "efficientnetb0": "efficientnet_b0"}


def canonical_arch(arch: str) -> str:
    """An architecture's name as :data:`ARCHITECTURES` spells it (aliases and case folded)."""
    a = ALIASES.get(arch.lower(), arch.lower())
    if a not in ARCHITECTURES:
        raise ArchitectureError(f"unknown architecture {arch!r}: choose one of {', '.join(ARCHITECTURES)}")
    return a
