"""The networks: the paper's VGG-16 against torchvision's layout, the fast default, the registry."""

import pytest
import torch

from i2j.errors import ArchitectureError, CheckpointError
from i2j.sensor.models import ARCHITECTURES, build_model, canonical_arch, default_preprocess
from i2j.sensor.models.backbones import torchvision_available
from i2j.sensor.models.vgg16 import TORCHVISION_FEATURES, VGG16Joints, load_imagenet_features

# torchvision.models.vgg16().features, blocks 1–4 (indices 0..23), copied from its definition
# (cfg "D": 64,64,M,128,128,M,256,256,256,M,512,512,512,M,...): name → shape.
TORCHVISION_VGG16_BLOCKS_1_4 = {
    "features.0.weight": (64, 3, 3, 3), "features.0.bias": (64,),
    "features.2.weight": (64, 64, 3, 3), "features.2.bias": (64,),
    "features.5.weight": (128, 64, 3, 3), "features.5.bias": (128,),
    "features.7.weight": (128, 128, 3, 3), "features.7.bias": (128,),
    "features.10.weight": (256, 128, 3, 3), "features.10.bias": (256,),
    "features.12.weight": (256, 256, 3, 3), "features.12.bias": (256,),
    "features.14.weight": (256, 256, 3, 3), "features.14.bias": (256,),
    "features.17.weight": (512, 256, 3, 3), "features.17.bias": (512,),
    "features.19.weight": (512, 512, 3, 3), "features.19.bias": (512,),
    "features.21.weight": (512, 512, 3, 3), "features.21.bias": (512,),
}
# what torchvision's file has beyond blocks 1–4 (block 5 and the classifier): must be ignored
TORCHVISION_VGG16_REST = {
    "features.24.weight": (512, 512, 3, 3), "features.24.bias": (512,),
    "features.26.weight": (512, 512, 3, 3), "features.26.bias": (512,),
    "features.28.weight": (512, 512, 3, 3), "features.28.bias": (512,),
    "classifier.0.weight": (4096, 25088), "classifier.0.bias": (4096,),
}


def test_vgg16_parameter_names_and_shapes_match_torchvision():
    m = VGG16Joints(1)
    conv = {k: tuple(p.shape) for k, p in m.named_parameters() if k.startswith("features.")}
    assert conv == TORCHVISION_VGG16_BLOCKS_1_4
    assert dict(TORCHVISION_FEATURES) == TORCHVISION_VGG16_BLOCKS_1_4
    # blocks 1–4 only: the fourth pool is the last layer; 300 → 18 after four pools
    assert isinstance(m.features[-1], torch.nn.MaxPool2d) and len(m.features) == 24
    assert m.head.in_features == 512 * 18 * 18
    assert m.head.out_features == 2  # one value and one log σ per joint


def test_vgg16_forward_shapes_small_input():
    m = VGG16Joints(2, input_size=(64, 48))
    v, ls = m(torch.rand(2, 3, 48, 64))
    assert v.shape == (2, 2) and ls.shape == (2, 2)


def _fake_torchvision_file(path, shapes, seed=0):
    g = torch.Generator().manual_seed(seed)
    sd = {k: torch.randn(s, generator=g) * 0.01 for k, s in shapes.items()}
    torch.save(sd, path)
    return sd


def test_vgg16_loads_a_torchvision_layout_weights_file(tmp_path):
    f = tmp_path / "vgg16.pth"
    shapes = dict(TORCHVISION_VGG16_BLOCKS_1_4)
    shapes.update({k: v for k, v in TORCHVISION_VGG16_REST.items() if not k.startswith("classifier")})
    sd = _fake_torchvision_file(f, shapes)
    m = VGG16Joints(1, input_size=(32, 32))
    loaded = load_imagenet_features(m, f)
    assert len(loaded) == 20
    assert torch.equal(m.features[0].weight, sd["features.0.weight"])
    assert torch.equal(m.features[21].bias, sd["features.21.bias"])


def test_vgg16_refuses_wrong_weights_files(tmp_path):
    m = VGG16Joints(1, input_size=(32, 32))
    bad_shape = dict(TORCHVISION_VGG16_BLOCKS_1_4, **{"features.5.weight": (128, 32, 3, 3)})
    _fake_torchvision_file(tmp_path / "shape.pth", bad_shape)
    with pytest.raises(CheckpointError, match=r"features\.5\.weight has shape"):
        load_imagenet_features(m, tmp_path / "shape.pth")
    missing = {k: v for k, v in TORCHVISION_VGG16_BLOCKS_1_4.items() if k != "features.19.bias"}
    _fake_torchvision_file(tmp_path / "missing.pth", missing)
    with pytest.raises(CheckpointError, match="missing"):
        load_imagenet_features(m, tmp_path / "missing.pth")
    (tmp_path / "garbage.pth").write_bytes(b"not a torch file at all")
    with pytest.raises(CheckpointError, match="not a torch weights file"):
        load_imagenet_features(m, tmp_path / "garbage.pth")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_imagenet_features(m, tmp_path / "absent.pth")


def test_fast_model_value_and_sigma_per_joint():
    pre = default_preprocess("fast")
    m = build_model("fast", 3, pre).eval()
    v, ls = m(torch.rand(4, 3, pre.height, pre.width))
    assert v.shape == (4, 3) and ls.shape == (4, 3)
    assert torch.isfinite(torch.exp(ls)).all() and (torch.exp(ls) > 0).all()
    # the output affine maps raw units to radians and scales σ with the gain
    m.set_output_affine([1.0, 0, 0], [2.0, 1, 1])
    v2, ls2 = m(torch.rand(1, 3, pre.height, pre.width))
    assert torch.isfinite(v2).all()


def test_registry_names_and_errors():
    assert canonical_arch("MobileNet") == "mobilenet_v2"
    assert {"fast", "vgg16", "densenet121", "densenet201", "inception_v3", "efficientnet_b0",
            "mobilenet_v2"} <= set(ARCHITECTURES)
    with pytest.raises(ArchitectureError, match="unknown architecture"):
        build_model("resnet9000", 1)


@pytest.mark.skipif(torchvision_available(), reason="torchvision is installed: the backbones build")
@pytest.mark.parametrize("arch", ["densenet121", "densenet201", "inception_v3", "efficientnet_b0", "mobilenet"])
def test_backbones_say_torchvision_is_needed(arch):
    with pytest.raises(ArchitectureError, match="needs torchvision"):
        build_model(arch, 1)


def test_ensemble_value_is_the_mean_and_sigma_the_spread():
    from i2j.sensor.models import EnsembleJoints

    m = build_model("fast_ensemble", 2, default_preprocess("fast"), members=3).eval()
    assert isinstance(m, EnsembleJoints) and len(m.members) == 3
    x = torch.rand(2, 3, 96, 128)
    v, ls = m(x)
    vs = torch.stack([mem(x)[0] for mem in m.members])
    assert torch.allclose(v, vs.mean(0), atol=1e-6)
    assert torch.allclose(torch.exp(ls), torch.sqrt(vs.var(0) + 1e-6), rtol=1e-4)
    with pytest.raises(ValueError, match="at least 2"):
        build_model("fast_ensemble", 1, members=1)
