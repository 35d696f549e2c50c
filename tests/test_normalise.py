"""The exporter normalisations (onnx_surgery/normalise/): each pass on a tiny graph built the way
its exporter leaves it, and on one real export per exporter. A pass never changes the model."""
from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from onnx_surgery.graph import GraphIndex
from onnx_surgery.normalise import ORDER, PASSES, normalise


def _model(nodes, inits=(), inputs=(("x", [2, 3]),), outputs=(("y", None),)) -> onnx.ModelProto:
    g = helper.make_graph(
        nodes, "g",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs],
        [numpy_helper.from_array(np.asarray(a, np.float32), n) for n, a in inits])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def _run(model, name):
    gi = GraphIndex(model)
    before = model.SerializeToString()
    found = normalise(gi)
    assert model.SerializeToString() == before   # the written model is never touched
    return gi, found, found.by_pass.get(name, [])


def test_every_registered_pass_runs_once_in_a_fixed_order():
    assert sorted(ORDER) == sorted(PASSES) and len(ORDER) == len(set(ORDER))
    assert all(PASSES[n].doc for n in ORDER)


def _constant(name: str, a, dt: int = TensorProto.FLOAT) -> onnx.NodeProto:
    value = helper.make_tensor(name, dt, np.shape(a), np.ravel(a).tolist())
    return helper.make_node("Constant", [], [name], value=value)


def test_torch_legacy_constants_are_weights():
    c = _constant
    nodes = [c("scale", [1.0, 2.0, 3.0]), c("bias", [0.0, 0.0, 0.0]), c("mean", [0.5, 0.5, 0.5]),
             c("var", [1.0, 1.0, 2.0]),
             c("eps", 1e-5), c("axes", [1], TensorProto.INT64),
             helper.make_node("BatchNormalization", ["x", "scale", "bias", "mean", "var"], ["y"])]
    gi, _, lines = _run(_model(nodes), "torch-legacy-constants")
    assert {"scale", "bias", "mean", "var"} <= set(gi.weights)
    assert "eps" not in gi.weights and "axes" not in gi.weights   # a scalar, an index list
    assert len(lines) == 4 and gi.weight_alias == {}


def test_torch_legacy_identity_reads_are_aliases():
    nodes = [helper.make_node("Identity", ["w"], ["onnx::MatMul_7"]),
             helper.make_node("Identity", ["onnx::MatMul_7"], ["onnx::MatMul_8"]),
             helper.make_node("Identity", ["x"], ["x2"]),
             helper.make_node("MatMul", ["x2", "onnx::MatMul_8"], ["y"])]
    gi, _, lines = _run(_model(nodes, [("w", np.ones((3, 4)))]), "torch-legacy-aliases")
    assert gi.weight_alias == {"onnx::MatMul_7": "w", "onnx::MatMul_8": "onnx::MatMul_7"}
    assert gi.weights["onnx::MatMul_8"] is gi.inits["w"] and "x2" not in gi.weights
    assert len(lines) == 2
    np.testing.assert_array_equal(gi.array("onnx::MatMul_7"), np.ones((3, 4)))


def test_torch_legacy_export_reads_equal_tensors_through_identity():
    import torch
    from helpers import torch_export
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    m = torch_export(net, (torch.zeros(2, 3),), dynamo=False)
    gi, _, lines = _run(m, "torch-legacy-aliases")
    # a fresh BatchNorm: running_var equals weight (ones), running_mean equals bias (zeros)
    assert gi.weight_alias == {"1.running_var": "1.weight", "1.running_mean": "1.bias"}, lines


def _scoped(node, scopes: str):
    entry = node.metadata_props.add()
    entry.key, entry.value = "pkg.torch.onnx.name_scopes", scopes
    return node


def test_torch_dynamo_scopes_name_the_module():
    gemm = helper.make_node("Gemm", ["x", "w"], ["h"], name="node_linear")
    nodes = [_scoped(gemm, "['', 'head', 'head.0', 'linear']"),
             _scoped(helper.make_node("Relu", ["h"], ["r"], name="node_relu"), "['', 'act']"),
             _scoped(helper.make_node("Identity", ["r"], ["y"], name="node_id"), "not a list")]
    _, found, lines = _run(_model(nodes, [("w", np.ones((3, 4)))]), "torch-dynamo-scopes")
    assert found.scoped_ids == {0: "head.0", 1: "act"} and len(lines) == 2


def test_torch_dynamo_recurrent_nodes_take_the_call_name():
    nodes = [helper.make_node("LSTM", ["x", "w", "r"], ["y"], name="node_lstm__2", hidden_size=4),
             helper.make_node("Relu", ["y"], ["z"], name="node_relu__3")]
    _, found, lines = _run(_model(nodes, [("w", np.ones((1, 16, 3))), ("r", np.ones((1, 16, 4)))],
                                  inputs=(("x", [5, 2, 3]),), outputs=(("z", None),)), "torch-dynamo-recurrent-names")
    assert found.named_ids.get(0) == "lstm" and 1 not in found.named_ids and len(lines) == 1


def test_torch_dynamo_export_records_module_scopes():
    import torch
    from helpers import torch_export

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1, self.out = torch.nn.Linear(3, 4), torch.nn.Linear(4, 2)

        def forward(self, x):
            return self.out(torch.relu(self.fc1(x)))
    m = torch_export(Net(), (torch.zeros(2, 3),), dynamo=True)
    _, found, _ = _run(m, "torch-dynamo-scopes")
    gemms = [found.scoped_ids.get(k) for k, n in enumerate(m.graph.node) if n.op_type == "Gemm"]
    assert gemms == ["fc1", "out"], gemms


def test_tf2onnx_fused_nodes_take_a_neighbours_scope():
    nodes = [helper.make_node("Transpose", ["x"], ["xt"], name="sequential/lstm/transpose", perm=[1, 0, 2]),
             helper.make_node("LSTM", ["xt", "w", "r"], ["h"], name="LSTM__72", hidden_size=4),
             helper.make_node("Squeeze", ["h"], ["y"], name="sequential/lstm/Squeeze")]
    _, found, lines = _run(_model(nodes, [("w", np.ones((1, 16, 3))), ("r", np.ones((1, 16, 4)))],
                                  inputs=(("x", [2, 5, 3]),)), "tf2onnx-fused-names")
    assert found.named_ids == {1: "lstm"} and len(lines) == 1   # the scoped neighbours keep their own names


def test_tf2onnx_tensordot_groups_matmul_reshape_add():
    nodes = [helper.make_node("Reshape", ["x", "flat"], ["x2"], name="sequential/dense/Tensordot/Reshape"),
             helper.make_node("MatMul", ["x2", "w"], ["m"], name="sequential/dense/Tensordot/MatMul"),
             helper.make_node("Reshape", ["m", "back"], ["r"], name="sequential/dense/Tensordot"),
             helper.make_node("Add", ["r", "b"], ["y"], name="sequential/dense/BiasAdd")]
    inits = [("w", np.ones((3, 4))), ("b", np.zeros(4))]
    m = _model(nodes, inits, inputs=(("x", [2, 5, 3]),))
    m.graph.initializer.extend([numpy_helper.from_array(np.array([-1, 3], np.int64), "flat"),
                                numpy_helper.from_array(np.array([2, 5, 4], np.int64), "back")])
    _, found, lines = _run(m, "tf2onnx-tensordot")
    assert found.tensordot == {"m": "r"} and len(lines) == 1


def test_tf2onnx_export_of_a_keras_lstm_and_3d_dense():
    import keras
    from helpers import keras_export
    model = keras.Sequential([keras.Input((5, 3)), keras.layers.LSTM(4, return_sequences=True), keras.layers.Dense(2)])
    model.layers[-1].bias.assign(np.ones(2, np.float32))   # (tf2onnx drops a zero bias)
    m = keras_export(model, (5, 3))
    gi, found, _ = _run(m, "tf2onnx-tensordot")
    lstm = [k for k, n in enumerate(m.graph.node) if n.op_type == "LSTM"]
    assert lstm and all(found.named_ids.get(k) == "lstm" for k in lstm), found.named_ids
    assert len(found.tensordot) == 1
    (matmul_out, reshaped), = found.tensordot.items()
    assert gi.node(gi.producer[matmul_out]).op_type == "MatMul" and gi.node(gi.consumers[reshaped][0]).op_type == "Add"


def test_torch_parameter_names_give_the_module():
    nodes = [helper.make_node("Gemm", ["x", "head.0.weight"], ["h"], transB=1),
             helper.make_node("MatMul", ["h", "proj"], ["y"])]
    _, found, lines = _run(_model(nodes, [("head.0.weight", np.ones((4, 3))), ("proj", np.ones((4, 2)))]),
                           "torch-parameter-names")
    assert found.param_modules == {"head.0.weight": "head.0"} and len(lines) == 1
