"""timm's attention through torch's legacy exporter (issue 21): `qkv.reshape(B, N, 3, heads, head_dim)
.permute(2, 0, 3, 1, 4).unbind(0)` is a Split of the packed q, k, v axis (one of the axes the heads
are spread over) then Squeezes. The Split picks q, k and v along that axis; it used to pass the
whole grid through when the split axis was not the tensor's first unit axis ("axis 0 of shape
[1, ...] cannot hold 3 units"). A reduced timm ViT, real exporter, our own onnxruntime comparison.

Slow (about 15 s of CPU)."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct
from onnx_surgery.converters.torchvision_shim import import_torchvision


def vit(seed: int, **kw) -> torch.nn.Module:
    import_torchvision()
    import timm

    torch.manual_seed(seed)
    m = timm.create_model("vit_small_patch16_224", pretrained=False, depth=1, img_size=32, patch_size=8,
                          **{"embed_dim": 48, "num_heads": 3, **kw})
    with torch.no_grad():
        for p in m.parameters():  # timm starts some at constants (norms, biases)
            p.add_(torch.randn_like(p) * 0.1)
    return m.eval()


@pytest.mark.parametrize(("new", "init"), [(dict(num_classes=1010, mlp_ratio=6.0), "preserve"),
                                           (dict(embed_dim=96, num_heads=6), "clone")], ids=["classes+mlp", "2x-clone"])
def test_timm_vit_legacy_export_splits_q_k_v(tmp_path, new, init):
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    x = torch.randn(2, 3, 32, 32)
    ct.export(vit(0), (x,), paths["old"], input_names=["image"], output_names=["out"], dynamo=False)
    ct.export(vit(1, **new), (x,), paths["new"], input_names=["image"], output_names=["out"], dynamo=False)
    result = onnx_surgery.surgery(paths["old"], paths["new"], init=init, atol=1e-4, rtol=1e-4, progress=False)
    result.save(paths["result"])
    assert result.plan.expected_preserved and result.verification.preserved
    probe = np.random.default_rng(3).standard_normal((3, 3, 32, 32)).astype(np.float32)
    a = ort.InferenceSession(paths["old"]).run(None, {"image": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"image": probe})[0]
    assert float(np.abs(a - b[:, : a.shape[1]]).max()) <= 1e-5
