"""Swin's and MaxViT's relative position bias through the dynamo exporter (issue 21): the bias is
`table[index]` with the index a constant buffer, and onnxscript's optimizer folded that Gather into
a constant holding the values of the table the converter had randomised to find its initializers,
so `converters.torch.export` refused its own export (0.031 off at swin_t). The converter keeps a
parameter read through an index unfolded: the table is an initializer, in the parameter map, and
the export reproduces the module. Reduced torchvision models, real exporter, real onnxruntime.

Slow (about 30 s of CPU): two dynamo exports."""
from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from onnx_surgery.converters import torch as ct
from onnx_surgery.converters.torchvision_shim import import_torchvision


def swin() -> torch.nn.Module:
    import_torchvision()
    from torchvision.models.swin_transformer import SwinTransformer

    return SwinTransformer(patch_size=[4, 4], embed_dim=24, depths=[2, 2], num_heads=[1, 2], window_size=[4, 4],
                           num_classes=10)


def maxvit() -> torch.nn.Module:
    import_torchvision()
    from torchvision.models.maxvit import MaxVit

    return MaxVit(input_size=(64, 64), stem_channels=16, partition_size=4, block_channels=[16, 32],
                  block_layers=[1, 1], head_dim=8, stochastic_depth_prob=0.0, num_classes=10)


@pytest.mark.parametrize("build", [swin, maxvit], ids=["swin", "maxvit"])
def test_relative_position_tables_stay_parameters(tmp_path, build):
    torch.manual_seed(0)
    module = build().eval()
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "relative_position_bias_table" in name:
                p.normal_(0, 1.0)  # torchvision starts it near zero: make it count
    x = torch.randn(2, 3, 64, 64)
    path = tmp_path / "m.onnx"
    ct.export(module, (x,), path, input_names=["image"], output_names=["out"], dynamo=True)  # checks itself
    model = onnx.load(path)
    meta = {p.key: p.value for p in model.metadata_props}
    tables = [e for e in json.loads(meta["onnx_surgery.param_map"])["params"]
              if e["param"].endswith("relative_position_bias_table")]
    assert tables and all(e["initializer"] in {i.name for i in model.graph.initializer} for e in tables)
    probe = torch.randn(3, 3, 64, 64)
    with torch.no_grad():
        want = module(probe).numpy()
    got = ort.InferenceSession(str(path)).run(None, {"image": probe.numpy()})[0]
    assert float(np.abs(got - want).max()) <= 1e-4


class ReshapedGamma(torch.nn.Module):
    """timm's ConvNeXt layer scale, `x * gamma.reshape(1, -1, 1, 1)`: both exporters fold the reshape."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)
        self.gamma = torch.nn.Parameter(torch.randn(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x) * self.gamma.reshape(1, -1, 1, 1)


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_a_parameter_folded_into_a_reshape_is_found_and_loads_back(tmp_path, dynamo):
    torch.manual_seed(0)
    module = ReshapedGamma().eval()
    path = tmp_path / "m.onnx"
    ct.export(module, (torch.randn(2, 3, 8, 8),), path, input_names=["x"], output_names=["y"], dynamo=dynamo)
    meta = {p.key: p.value for p in onnx.load(path).metadata_props}
    entry = next(e for e in json.loads(meta["onnx_surgery.param_map"])["params"] if e["param"] == "gamma")
    assert entry["transform"] == "reshape" and entry["initializer"]
    fresh = ReshapedGamma()
    ct.load_weights(fresh, path)
    assert torch.equal(fresh.gamma, module.gamma)
