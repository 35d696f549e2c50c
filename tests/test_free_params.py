"""Free parameters (issue 21 point 1): trained tensors used outside any layer, exported by the real
torch exporter and checked by our own onnxruntime run of old against result.

ViT's class token (concatenated to the patch embeddings through an Expand), DeiT's two tokens in one
Concat and a layer-scale gamma [C, 1, 1] are copied by their units like any other tensor; a
parameter no unit ids reach is a plan reason naming it, so the plan never expects preservation
while it keeps a new value.

Slow (about 30 s of CPU): small ViT and DeiT models traced by the dynamo exporter."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct
from onnx_surgery.converters.torchvision_shim import import_torchvision


def randomised(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every parameter random (torchvision starts the class token and the head at zero)."""
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0, 0.3)
    return module.eval()


def vit(seed: int, hidden: int = 16, mlp: int = 32, classes: int = 10) -> torch.nn.Module:
    import_torchvision()
    from torchvision.models.vision_transformer import VisionTransformer

    return randomised(
        VisionTransformer(image_size=32, patch_size=8, num_layers=1, num_heads=hidden // 8, hidden_dim=hidden,
                          mlp_dim=mlp, num_classes=classes),
        seed,
    )


class LayerScale(torch.nn.Module):
    """ConvNeXt's `x * layer_scale` with the gamma stored [C, 1, 1] (torchvision's CNBlock)."""

    def __init__(self, channels: int, classes: int) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, channels, 3, padding=1)
        self.layer_scale = torch.nn.Parameter(torch.randn(channels, 1, 1))
        self.head = torch.nn.Linear(channels, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head((self.conv(x) * self.layer_scale).mean((2, 3)))


class TwoTokens(torch.nn.Module):
    """DeiT's `cat(cls, dist, x)`: two parameters in one Concat."""

    def __init__(self, width: int, classes: int = 3) -> None:
        super().__init__()
        self.proj = torch.nn.Linear(4, width)
        self.cls = torch.nn.Parameter(torch.randn(1, 1, width))
        self.dist = torch.nn.Parameter(torch.randn(1, 1, width))
        self.head = torch.nn.Linear(width, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.proj(x)
        b = h.shape[0]
        return self.head(torch.cat([self.cls.expand(b, -1, -1), self.dist.expand(b, -1, -1), h], 1).mean(1))


class PositionGate(torch.nn.Module):
    """A parameter with one value per position, not per unit (`x * gate[T, 1]`): no unit ids reach it."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.proj = torch.nn.Linear(4, width)
        self.gate = torch.nn.Parameter(torch.randn(5, 1))
        self.head = torch.nn.Linear(width, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head((self.proj(x) * self.gate).mean(1))


def surgery(tmp_path, old: torch.nn.Module, new: torch.nn.Module, x: torch.Tensor, init: str = "preserve"):
    """Export both, run the surgery (verification on), and compare old against result ourselves."""
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    ct.export(old, (x,), paths["old"], input_names=["x"], output_names=["y"])
    ct.export(new, (x,), paths["new"], input_names=["x"], output_names=["y"])
    result = onnx_surgery.surgery(paths["old"], paths["new"], init=init, progress=False)
    result.save(paths["result"])
    probe = torch.randn(x.shape, generator=torch.Generator().manual_seed(7)).numpy()
    a = ort.InferenceSession(paths["old"]).run(None, {"x": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"x": probe})[0]
    return result, float(np.abs(a - b[..., : a.shape[-1]]).max())


def free_layers(result) -> dict[str, str]:
    return {lp.id: lp.status for lp in result.plan.layers if lp.kind == "free"}


@pytest.mark.parametrize(
    ("new", "init"),
    [(dict(classes=12, mlp=48), "preserve"), (dict(hidden=32, mlp=64), "clone")],
    ids=["classes+mlp", "2x-clone"],
)
def test_vit_class_token_is_copied_by_its_units(tmp_path, new, init):
    x = torch.randn(2, 3, 32, 32)
    result, diff = surgery(tmp_path, vit(0), vit(1, **new), x, init)
    assert free_layers(result) == {"class_token": "transferred"}
    assert result.plan.expected_preserved and result.verification.preserved
    assert diff <= 1e-5


def test_layer_scale_gamma_follows_wider_channels(tmp_path):
    x = torch.randn(2, 3, 8, 8)
    result, diff = surgery(tmp_path, randomised(LayerScale(4, 3), 0), randomised(LayerScale(6, 5), 1), x)
    assert free_layers(result) == {"layer_scale": "transferred"}
    assert result.plan.expected_preserved and result.verification.preserved
    assert diff <= 1e-5


def test_class_and_distillation_tokens_in_one_concat(tmp_path):
    result, diff = surgery(tmp_path, randomised(TwoTokens(8), 0), randomised(TwoTokens(8, 5), 1), torch.randn(2, 5, 4))
    assert free_layers(result) == {"cls": "transferred"}  # one layer, the second token its slot param2
    assert result.plan.expected_preserved and result.verification.preserved
    assert diff <= 1e-5


def test_a_parameter_no_unit_ids_reach_is_a_reason_naming_it(tmp_path):
    x = torch.randn(2, 5, 4)
    result, diff = surgery(tmp_path, randomised(PositionGate(8), 0), randomised(PositionGate(12), 1), x)
    assert free_layers(result) == {}
    assert not result.plan.expected_preserved
    assert any("'gate'" in r and "is in no layer" in r for r in result.plan.reasons)
    assert diff > 1e-3 and not result.verification.preserved  # the kept values do change the function
