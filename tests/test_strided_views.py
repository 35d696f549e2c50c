"""ConvNeXt's strided view (issue 21): torch's dynamo exporter writes the `as_strided` of torchvision's
ConvNeXt classifier (the LayerNorm2d permute of the pooled [B, C, 1, 1]) as a Gather over the
flattened tensor with an index table computed from the batch size. The pass
`torch-dynamo-strided-views` recognises a table that reads the tensor in its own order, so the
Gather's output carries that tensor's units. A reduced ConvNeXt (two stages of one block) through
the real exporter, checked by our own onnxruntime run of old against result.

Slow (about 20 s of CPU): four dynamo exports."""
from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper

import onnx_surgery
from onnx_surgery.converters import torch as ct
from onnx_surgery.converters.torchvision_shim import import_torchvision
from onnx_surgery.graph import GraphIndex
from onnx_surgery.normalise import normalise


def convnext(seed: int, classes: int = 10, widths: tuple[int, int] = (24, 48)) -> torch.nn.Module:
    import_torchvision()
    from torchvision.models.convnext import CNBlockConfig, ConvNeXt

    torch.manual_seed(seed)
    m = ConvNeXt(block_setting=[CNBlockConfig(widths[0], widths[1], 1), CNBlockConfig(widths[1], None, 1)],
                 num_classes=classes)
    with torch.no_grad():
        for p in m.parameters():  # layer scale starts at 1e-6: the blocks would barely count
            p.normal_(0, 0.3)
    return m.eval()


def surgery(tmp_path, old: torch.nn.Module, new: torch.nn.Module, init: str):
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    x = torch.randn(2, 3, 32, 32)
    ct.export(old, (x,), paths["old"], input_names=["image"], output_names=["out"], dynamo=True)
    ct.export(new, (x,), paths["new"], input_names=["image"], output_names=["out"], dynamo=True)
    result = onnx_surgery.surgery(paths["old"], paths["new"], init=init, atol=1e-4, rtol=1e-4, progress=False)
    result.save(paths["result"])
    probe = np.random.default_rng(3).standard_normal((3, 3, 32, 32)).astype(np.float32)
    a = ort.InferenceSession(paths["old"]).run(None, {"image": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"image": probe})[0]
    return result, paths, float(np.abs(a - b[:, : a.shape[1]]).max())


@pytest.mark.parametrize(("new", "init"), [(dict(classes=12), "preserve"), (dict(widths=(48, 96)), "clone")],
                         ids=["classes+2", "2x-clone"])
def test_convnext_strided_view_carries_the_pooled_units(tmp_path, new, init):
    result, paths, diff = surgery(tmp_path, convnext(0), convnext(1, **new), init)
    found = normalise(onnx.load(paths["old"]))
    assert any("strided view" in line for line in found.by_pass["torch-dynamo-strided-views"])
    assert result.plan.expected_preserved and result.verification.preserved
    assert diff <= 1e-5


def view_graph(index: np.ndarray) -> onnx.ModelProto:
    """y = Gather(Reshape(x [B, 2, 3], [-1]), Range(0, B) * 6 [B,1,1] + index): a view of x by `index`."""
    nodes = [
        helper.make_node("Shape", ["x"], ["s"], start=0, end=1),
        helper.make_node("Squeeze", ["s"], ["b"]),
        helper.make_node("Range", ["zero", "b", "one"], ["r"]),
        helper.make_node("Mul", ["r", "six"], ["r6"]),
        helper.make_node("Unsqueeze", ["r6", "axes"], ["rows"]),
        helper.make_node("Add", ["rows", "index"], ["idx"]),
        helper.make_node("Reshape", ["x", "flat"], ["f"]),
        helper.make_node("Gather", ["f", "idx"], ["y"], axis=0),
    ]
    inits = [helper.make_tensor(n, TensorProto.INT64, [], [v]) for n, v in (("zero", 0), ("one", 1), ("six", 6))]
    inits += [helper.make_tensor("axes", TensorProto.INT64, [2], [1, 2]),
              helper.make_tensor("flat", TensorProto.INT64, [1], [-1]),
              helper.make_tensor("index", TensorProto.INT64, list(index.shape), index.ravel().tolist())]
    graph = helper.make_graph(nodes, "view", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 2, 3])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", 2, 3])], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def test_only_a_view_in_the_tensors_own_order_is_recognised():
    own = np.arange(6).reshape(1, 2, 3)
    swapped = np.array([[[0, 2, 4], [1, 3, 5]]])  # the strides of a transpose: not x
    for index, expected in ((own, True), (swapped, False)):
        model = view_graph(index)
        x = np.random.default_rng(0).standard_normal((2, 2, 3)).astype(np.float32)
        y = ort.InferenceSession(model.SerializeToString()).run(None, {"x": x})[0]
        assert np.array_equal(y, x) == expected  # the graph means what the pass is asked to tell
        assert (GraphIndex(model).found.views == {}) and (normalise(model).views == ({"y": "x"} if expected else {}))
