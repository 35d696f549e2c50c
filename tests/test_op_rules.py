"""Each op rule of onnx_surgery.rules on its own: a one- or two-node graph, units on one input, the
unit ids of the output. Then the op properties the phases ask for, and input-axis inference (the
propagation's axis mode)."""
from __future__ import annotations

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper

from onnx_surgery.errors import SurgeryError
from onnx_surgery.graph import GraphIndex
from onnx_surgery.layers import find_layers
from onnx_surgery.propagate import Propagation, input_axis
from onnx_surgery.rules import covered_ops, ops_with, props
from onnx_surgery.units import TU, UnitTable

F = TensorProto.FLOAT


def run(nodes, inputs, units, inits=(), opset=18, outputs=("y",)):
    """Propagate: `inputs` name -> shape; `units` name -> (axis, n), ids `<name>/<k>`."""
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info(n, F, s) for n, s in inputs.items()],
        [helper.make_tensor_value_info(o, F, None) for o in outputs],
        initializer=[numpy_helper.from_array(np.asarray(v, dtype=np.int64 if np.asarray(v).dtype.kind == "i" else np.float32), n)
                     for n, v in dict(inits).items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    gi = GraphIndex(model, "m")
    table = UnitTable()
    seeds = {n: TU(a, [table.add(f"{n}/{k}") for k in range(c)], len(inputs[n])) for n, (a, c) in units.items()}
    p = Propagation(gi, [], seeds, table)
    p.run()
    return p


def ids(p, name="y"):
    tu = p.units[name]
    return None if tu is None else (tu.axis, p.table.resolve(tu.ids))


X = [f"x/{k}" for k in range(3)]


# -- elementwise ---------------------------------------------------------------------------------

UNARY = ["Relu", "LeakyRelu", "Tanh", "Sigmoid", "Elu", "Selu", "Celu", "Softplus", "Softsign", "Gelu", "HardSigmoid",
         "HardSwish", "Mish", "ThresholdedRelu", "Clip", "Identity", "Dropout", "Neg", "Abs", "Exp", "Log", "Sqrt",
         "Reciprocal", "Erf", "Floor", "Ceil", "Round", "Sign", "Sin", "Cos", "IsNaN", "IsInf"]
SPECIAL = {"Cast": {"to": F}, "MaxPool": {"kernel_shape": [2, 2]}, "AveragePool": {"kernel_shape": [2, 2]},
           "LpPool": {"kernel_shape": [2, 2]}, "LRN": {"size": 3}, "Swish": {}}


@pytest.mark.parametrize("op", UNARY + sorted(SPECIAL))
def test_unary_passes_the_units(op):
    opset = 24 if op == "Swish" else 18
    p = run([helper.make_node(op, ["x"], ["y"], **SPECIAL.get(op, {}))], {"x": [2, 3, 4, 4]}, {"x": (1, 3)}, opset=opset)
    assert ids(p) == (1, X)


def test_resize_and_castlike_pass_the_units_of_their_data():
    p = run([helper.make_node("Resize", ["x", "", "s"], ["y"])], {"x": [2, 3, 4, 4]}, {"x": (1, 3)},
            inits={"s": [1.0, 1.0, 2.0, 2.0]})
    assert ids(p) == (1, X)
    p = run([helper.make_node("CastLike", ["x", "t"], ["y"])], {"x": [2, 3]}, {"x": (1, 3)}, inits={"t": [0.0]})
    assert ids(p) == (1, X)


@pytest.mark.parametrize("op", ["Add", "Sub", "Mul", "Div", "Pow", "Max", "Min", "Mean", "Sum", "PRelu"])
def test_elementwise_with_a_constant_keeps_the_units_broadcast(op):
    p = run([helper.make_node(op, ["x", "c"], ["y"])], {"x": [2, 5, 3]}, {"x": (2, 3)}, inits={"c": np.ones([3], np.float32)})
    assert ids(p) == (2, X)
    assert any("one value per unit" in n for n in p.notes)


@pytest.mark.parametrize("op", ["Add", "Mul", "Max", "Sum"])
def test_elementwise_of_two_carriers_makes_their_units_one(op):
    p = run([helper.make_node(op, ["x", "z"], ["y"])], {"x": [2, 3], "z": [2, 3]}, {"x": (1, 3), "z": (1, 3)})
    assert ids(p)[0] == 1 and p.table.resolve(p.units["z"].ids) == ids(p)[1]


def test_elementwise_operands_on_different_axes_are_refused():
    with pytest.raises(SurgeryError, match="different axes"):
        run([helper.make_node("Add", ["x", "z"], ["y"])], {"x": [3, 3], "z": [3, 3]}, {"x": (1, 3), "z": (0, 3)})


def test_where_pairs_its_two_carrying_branches():
    p = run([helper.make_node("Cast", ["x"], ["b"], to=TensorProto.BOOL), helper.make_node("Where", ["b", "x", "z"], ["y"])],
            {"x": [2, 3], "z": [2, 3]}, {"x": (1, 3), "z": (1, 3)})
    assert ids(p)[0] == 1


# -- shape ops -----------------------------------------------------------------------------------

def test_transpose_moves_the_unit_axis():
    p = run([helper.make_node("Transpose", ["x"], ["y"], perm=[0, 2, 3, 1])], {"x": [2, 3, 4, 4]}, {"x": (1, 3)})
    assert ids(p) == (3, X)


def test_pad_of_spatial_axes_passes_and_of_the_unit_axis_is_refused():
    p = run([helper.make_node("Pad", ["x", "pads"], ["y"])], {"x": [2, 3, 4]}, {"x": (1, 3)}, inits={"pads": [0, 0, 1, 0, 0, 1]})
    assert ids(p) == (1, X)
    with pytest.raises(SurgeryError, match="pads the unit axis"):
        run([helper.make_node("Pad", ["x", "pads"], ["y"])], {"x": [2, 3, 4]}, {"x": (1, 3)}, inits={"pads": [0, 1, 0, 0, 0, 0]})


def test_pad_by_an_amount_computed_from_static_shapes_passes_the_units():
    """timm's "same" padding under the legacy exporter: max(ceil(h / s) - 2, 0) rows at the bottom."""
    n = helper.make_node
    nodes = [n("Shape", ["x"], ["sh"]), n("Gather", ["sh", "two"], ["h"], axis=0),
             n("Cast", ["h"], ["hf"], to=F), n("Div", ["hf", "twof"], ["q"]), n("Ceil", ["q"], ["c"]),
             n("Cast", ["c"], ["ci"], to=TensorProto.INT64), n("Sub", ["ci", "two"], ["d"]), n("Clip", ["d", "zero"], ["e"]),
             n("Unsqueeze", ["e", "axes0"], ["e1"]), n("Concat", ["six", "e1", "one0"], ["pads"], axis=0),
             n("Pad", ["x", "pads"], ["y"])]
    inits = {"two": np.array(2), "twof": np.array(2.0), "zero": np.array(0), "axes0": [0], "six": [0] * 6, "one0": [0]}
    p = run(nodes, {"x": ["batch", 3, 5, 5]}, {"x": (1, 3)}, inits=inits)
    assert ids(p) == (1, X)


def test_concat_on_the_unit_axis_joins_the_ids_and_names_a_constant_part():
    p = run([helper.make_node("Concat", ["x", "z", "c"], ["y"], axis=1, name="cat")], {"x": [2, 3], "z": [2, 2]},
            {"x": (1, 3), "z": (1, 2)}, inits={"c": np.zeros([2, 1], np.float32)})
    axis, got = ids(p)
    assert axis == 1 and got[:5] == X + ["z/0", "z/1"] and len(got) == 6 and got[5].startswith("cat.2:")


def test_concat_off_the_unit_axis_pairs_the_parts():
    p = run([helper.make_node("Concat", ["x", "z"], ["y"], axis=0)], {"x": [2, 3], "z": [1, 3]}, {"x": (1, 3), "z": (1, 3)})
    assert ids(p)[0] == 1 and p.table.resolve(p.units["z"].ids) == ids(p)[1]


def test_concat_of_rotate_half_keeps_the_units_position_by_position():
    nodes = [helper.make_node("Slice", ["x", "h", "n", "ax"], ["hi"]), helper.make_node("Neg", ["hi"], ["nhi"]),
             helper.make_node("Slice", ["x", "z0", "h", "ax"], ["lo"]),
             helper.make_node("Concat", ["nhi", "lo"], ["y"], axis=-1)]
    p = run(nodes, {"x": [2, 4]}, {"x": (1, 4)}, inits={"h": [2], "n": [4], "z0": [0], "ax": [-1]})
    assert ids(p) == (1, [f"x/{k}" for k in range(4)])


def test_split_on_the_unit_axis_cuts_the_ids_and_off_it_copies_them():
    p = run([helper.make_node("Split", ["x", "s"], ["y", "w"], axis=1)], {"x": [2, 3]}, {"x": (1, 3)}, inits={"s": [1, 2]},
            outputs=("y", "w"))
    assert ids(p) == (1, X[:1]) and ids(p, "w") == (1, X[1:])
    p = run([helper.make_node("Split", ["x"], ["y", "w"], axis=0, num_outputs=2)], {"x": [2, 3]}, {"x": (1, 3)}, outputs=("y", "w"))
    assert ids(p) == ids(p, "w") == (1, X)


def test_slice_picks_units_on_the_unit_axis_only():
    p = run([helper.make_node("Slice", ["x", "s", "e", "a"], ["y"])], {"x": [4, 3]}, {"x": (1, 3)},
            inits={"s": [1], "e": [3], "a": [1]})
    assert ids(p) == (1, X[1:])
    p = run([helper.make_node("Slice", ["x", "s", "e", "a"], ["y"])], {"x": [4, 3]}, {"x": (1, 3)},
            inits={"s": [1], "e": [3], "a": [0]})
    assert ids(p) == (1, X)


def test_slice_by_bounds_computed_from_a_static_shape_picks_units():
    """The legacy exporter's `chunk(2, dim=1)`: the bounds are Shape -> Gather -> Add -> Div -> Mul, the
    channel count read from the units (the batch dim is symbolic)."""
    nodes = [helper.make_node("Shape", ["x"], ["sh"]), helper.make_node("Gather", ["sh", "one"], ["c"], axis=0),
             helper.make_node("Add", ["c", "one"], ["c1"]), helper.make_node("Div", ["c1", "two"], ["half"]),
             helper.make_node("Mul", ["half", "one"], ["end"]), helper.make_node("Slice", ["x", "zero", "end", "one"], ["y"])]
    p = run(nodes, {"x": ["batch", 3, 5]}, {"x": (1, 3)}, inits={"zero": [0], "one": [1], "two": [2]})
    assert ids(p) == (1, X[:2])
    nodes[1] = helper.make_node("Gather", ["sh", "zero"], ["c"], axis=0)   # the symbolic batch: still computed
    with pytest.raises(SurgeryError, match="computed bounds"):
        run(nodes, {"x": ["batch", 3, 5]}, {"x": (1, 3)}, inits={"zero": [0], "one": [1], "two": [2]})


def test_gather_picks_units_or_moves_the_unit_axis():
    p = run([helper.make_node("Gather", ["x", "i"], ["y"], axis=1)], {"x": [2, 3]}, {"x": (1, 3)}, inits={"i": [2, 0]})
    assert ids(p) == (1, ["x/2", "x/0"])
    p = run([helper.make_node("Gather", ["x", "i"], ["y"], axis=0)], {"x": [5, 3]}, {"x": (1, 3)},
            inits={"i": np.zeros([2, 2], np.int64)})
    assert ids(p) == (2, X)
    p = run([helper.make_node("Gather", ["x", "i"], ["y"], axis=1)], {"x": [2, 3]}, {"x": (1, 3)}, inits={"i": np.int64(1)})
    assert p.units["y"] is None


def test_expand_aligns_the_unit_axis_and_tile_must_not_repeat_it():
    p = run([helper.make_node("Expand", ["x", "s"], ["y"])], {"x": [2, 3]}, {"x": (1, 3)}, inits={"s": [4, 2, 3]})
    assert ids(p) == (2, X)
    p = run([helper.make_node("Tile", ["x", "r"], ["y"])], {"x": [2, 3]}, {"x": (1, 3)}, inits={"r": [2, 1]})
    assert ids(p) == (1, X)
    with pytest.raises(SurgeryError, match="repeats along the unit axis"):
        run([helper.make_node("Tile", ["x", "r"], ["y"])], {"x": [2, 3]}, {"x": (1, 3)}, inits={"r": [1, 2]})


def test_tile_by_repeats_computed_from_the_batch_size_keeps_the_units():
    """XCiT's `pos.repeat(B, 1, 1, 1)` under the legacy exporter: B is read from a symbolic shape."""
    nodes = [helper.make_node("Shape", ["x"], ["sh"]), helper.make_node("Gather", ["sh", "zero"], ["b"], axis=0),
             helper.make_node("Unsqueeze", ["b", "zero1"], ["b1"]), helper.make_node("Concat", ["b1", "ones"], ["r"], axis=0),
             helper.make_node("Tile", ["x", "r"], ["y"])]
    inits = {"zero": np.array(0), "zero1": [0], "ones": [1]}
    assert ids(run(nodes, {"x": ["batch", 3]}, {"x": (1, 3)}, inits=inits)) == (1, X)
    with pytest.raises(SurgeryError, match="repeats along the unit axis"):   # the batch's repeat on the unit axis
        run(nodes[:3] + [helper.make_node("Concat", ["ones", "b1"], ["r"], axis=0), nodes[4]], {"x": ["batch", 3]},
            {"x": (1, 3)}, inits=inits)


# -- reshape -------------------------------------------------------------------------------------

def test_flatten_names_each_feature_by_its_unit_and_position():
    p = run([helper.make_node("Flatten", ["x"], ["y"], axis=1)], {"x": [2, 3, 1, 2]}, {"x": (1, 3)})
    assert ids(p) == (1, [f"x/{c}@{w}/2" for c in range(3) for w in range(2)])


def test_squeeze_unsqueeze_and_reshape_keep_a_whole_unit_axis():
    p = run([helper.make_node("Unsqueeze", ["x", "a"], ["y"])], {"x": [2, 3]}, {"x": (1, 3)}, inits={"a": [0]})
    assert ids(p) == (2, X)
    p = run([helper.make_node("Squeeze", ["x", "a"], ["y"])], {"x": [2, 1, 3]}, {"x": (2, 3)}, inits={"a": [1]})
    assert ids(p) == (1, X)
    p = run([helper.make_node("Reshape", ["x", "s"], ["y"])], {"x": [2, 4, 3]}, {"x": (2, 3)}, inits={"s": [8, 3]})
    assert ids(p) == (1, X)


def test_a_reshape_that_cuts_the_unit_axis_spreads_the_units_over_two_axes():
    p = run([helper.make_node("Reshape", ["x", "s"], ["y"])], {"x": [2, 6]}, {"x": (1, 6)}, inits={"s": [2, 2, 3]})
    tu = p.units["y"]
    assert tu.grid == ((1, 2, 1, True), (2, 3, 1, True)) and p.table.resolve(tu.ids) == [f"x/{k}" for k in range(6)]


# -- reductions, norms, softmax, pools -----------------------------------------------------------

@pytest.mark.parametrize("op", ["Softmax", "LogSoftmax", "Hardmax"])
def test_softmax_passes_the_units_and_over_them_mixes(op):
    p = run([helper.make_node(op, ["x"], ["y"], axis=0)], {"x": [2, 3]}, {"x": (1, 3)})
    assert ids(p) == (1, X) and not p.mixers
    p = run([helper.make_node(op, ["x"], ["y"], axis=1)], {"x": [2, 3]}, {"x": (1, 3)})
    assert ids(p) == (1, X) and p.mixers[0][1] == X


def test_layernorm_without_weights_passes_the_units_and_mixes_them():
    p = run([helper.make_node("LayerNormalization", ["x", "g"], ["y"], axis=-1)], {"x": [2, 3]}, {"x": (1, 3)},
            inits={"g": np.ones([3], np.float32)})
    assert ids(p) == (1, X) and p.mixers[0][0].startswith("LayerNormalization")


REDUCE = ["ReduceMean", "ReduceMax", "ReduceMin", "ReduceSum", "ReduceProd", "ReduceL1", "ReduceL2", "ReduceLogSum",
          "ReduceLogSumExp", "ReduceSumSquare"]


@pytest.mark.parametrize("op", REDUCE)
def test_reduce_off_the_unit_axis_moves_it_and_over_it_removes_the_units(op):
    p = run([helper.make_node(op, ["x", "a"], ["y"], keepdims=0)], {"x": [2, 4, 3]}, {"x": (2, 3)}, inits={"a": [1]})
    assert ids(p) == (1, X)
    p = run([helper.make_node(op, ["x", "a"], ["y"], keepdims=1)], {"x": [2, 4, 3]}, {"x": (2, 3)}, inits={"a": [2]})
    assert p.units["y"] is None and p.mixers[0][1] == X


@pytest.mark.parametrize("op", ["GlobalAveragePool", "GlobalMaxPool", "GlobalLpPool"])
def test_global_pool_keeps_channel_units_and_mixes_pooled_ones(op):
    p = run([helper.make_node(op, ["x"], ["y"])], {"x": [2, 3, 4, 4]}, {"x": (1, 3)})
    assert ids(p) == (1, X)
    p = run([helper.make_node(op, ["x"], ["y"])], {"x": [2, 4, 3]}, {"x": (2, 3)})
    assert p.units["y"] is None and p.mixers


@pytest.mark.parametrize("op,attrs", [("ArgMax", {"axis": 1}), ("ArgMin", {"axis": 1}), ("Shape", {}), ("Size", {}),
                                      ("NonZero", {})])
def test_ops_whose_output_carries_no_units(op, attrs):
    p = run([helper.make_node(op, ["x"], ["y"], **attrs)], {"x": [2, 3]}, {"x": (1, 3)})
    assert p.units["y"] is None


# -- attention -----------------------------------------------------------------------------------

def test_matmul_of_activations_contracts_paired_units_and_keeps_the_others():
    p = run([helper.make_node("MatMul", ["x", "z"], ["y"])], {"x": [2, 3], "z": [3, 4]}, {"x": (1, 3), "z": (0, 3)})
    assert p.units["y"] is None and p.head_dims
    p = run([helper.make_node("MatMul", ["x", "z"], ["y"])], {"x": [3, 2], "z": [2, 5]}, {"x": (0, 3)})
    assert ids(p) == (0, X)


def test_einsum_as_a_matrix_product_maps_the_unit_axes_like_matmul():
    def einsum(equation, shapes, units):
        return run([helper.make_node("Einsum", list(shapes), ["y"], equation=equation)], shapes, units)

    p = einsum("bhid,bhjd->bhij", {"x": [2, 1, 4, 3], "z": [2, 1, 5, 3]}, {"x": (3, 3), "z": (3, 3)})
    assert p.units["y"] is None and p.head_dims  # Q K^T contracts the paired head dims
    assert ids(einsum("bji,jk->bik", {"x": [2, 4, 3], "z": [4, 5]}, {"x": (2, 3)})) == (1, X)  # moved to i's place
    assert ids(einsum("B J K, B I J -> B I K", {"z": [2, 4, 5], "x": [2, 3, 4]}, {"x": (1, 3)})) == (1, X)
    with pytest.raises(SurgeryError, match="no rule for this op"):
        einsum("bii->bi", {"x": [2, 3, 3]}, {"x": (1, 3)})


def test_attention_op_gives_the_values_units():
    nodes = [helper.make_node("Attention", ["q", "k", "v"], ["y"], q_num_heads=1, kv_num_heads=1)]
    shapes = {n: [2, 5, 3] for n in "qkv"}
    p = run(nodes, shapes, {"v": (2, 3)}, opset=23)
    assert ids(p) == (2, [f"v/{k}" for k in range(3)])


# -- the registry --------------------------------------------------------------------------------

def test_every_rule_here_is_tested():
    tested = set(UNARY) | set(SPECIAL) | {"Resize", "CastLike", "Add", "Sub", "Mul", "Div", "Pow", "Max", "Min", "Mean",
                                          "Sum", "PRelu", "Where", "Transpose", "Pad", "Concat", "Split", "Slice",
                                          "Gather", "Expand", "Tile", "Flatten", "Squeeze", "Unsqueeze", "Reshape",
                                          "Softmax", "LogSoftmax", "Hardmax", "LayerNormalization", "GlobalAveragePool",
                                          "GlobalMaxPool", "GlobalLpPool", "ArgMax", "ArgMin", "Shape", "Size",
                                          "NonZero", "MatMul", "Attention", "Einsum"} | set(REDUCE)
    # comparisons and bitwise ops share the broadcasting rule tested above (they take non-float inputs)
    shared = {"Equal", "Less", "Greater", "LessOrEqual", "GreaterOrEqual", "And", "Or", "Xor", "BitShift", "Mod", "Upsample"}
    assert set(covered_ops()) == tested | shared


# what analyse, clone, pairing and planner held as lists before they asked the registry
OLD_LISTS = {
    ("passes_axis",): {"Cast", "Identity", "Dropout", "Relu", "Tanh", "Sigmoid", "Neg", "Abs", "Clip", "LeakyRelu", "Elu",
                       "Selu", "Gelu"},   # analyse.PASS_AXIS, plus Gelu (missing there)
    ("arithmetic",): {"Div", "Mul", "Add", "Sub"},                                              # analyse.SCALE_OPS
    ("shape_only",): {"Reshape", "Transpose", "Identity", "Dropout", "Squeeze", "Unsqueeze", "Cast", "Flatten"},
    ("sums",): {"Add", "Sum"},                                                                  # analyse.writes_residual
    ("even_mixer",): {"LayerNormalization", "ReduceMean", "ReduceMax", "ReduceMin", "GlobalAveragePool", "GlobalMaxPool"},
    ("activation",): {"Relu", "Identity", "Dropout", "Tanh", "Sigmoid", "LeakyRelu", "Elu", "Selu", "Gelu", "Softplus",
                      "Clip"},                                                                  # planner._identity_is_exact
    ("no_op",): {"Identity", "Dropout"},
    ("nonnegative",): {"Relu", "Sigmoid", "Softmax", "Abs", "Exp", "Softplus"},
    ("keeps_sign",): {"Identity", "Dropout", "MaxPool", "Reshape", "Flatten", "Transpose", "Squeeze", "Unsqueeze",
                      "GlobalMaxPool", "AveragePool", "GlobalAveragePool"},
    ("reads_shape",): {"Shape", "Size"},                                                        # planner._behind_zero
    ("reads_shape", "from_shape"): {"Shape", "Size", "ConstantOfShape", "EyeLike"},             # pairing._SHAPE_OPS
}


@pytest.mark.parametrize("names", sorted(OLD_LISTS))
def test_property_queries_return_the_old_lists(names):
    assert set().union(*(ops_with(n) for n in names)) == OLD_LISTS[names]


def test_clone_pass_is_shape_only_without_permutes():
    assert ops_with("shape_only", without=("permutes",)) == {"Identity", "Cast", "Dropout", "Reshape", "Flatten",
                                                              "Squeeze", "Unsqueeze"}
    assert props("Transpose").permutes and not props("Conv").shape_only and props("Concat").grid


def test_an_unknown_property_is_an_error():
    with pytest.raises(ValueError, match="unknown op property"):
        ops_with("elementwize")


# -- the axis mode -------------------------------------------------------------------------------

def _conv_model(pre, shape, channels=3):
    """Nodes `pre` from graph input x to t, then a 1x1 Conv (a layer)."""
    inits = [numpy_helper.from_array(np.ones([4, channels, 1, 1], np.float32), "w"),
             numpy_helper.from_array(np.float32(255), "c"), numpy_helper.from_array(np.array([2, 1, 4, 4], np.int64), "s")]
    nodes = pre + [helper.make_node("Conv", ["t", "w"], ["y"], name="conv")]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", F, shape)],
                              [helper.make_tensor_value_info("y", F, None)], initializer=inits)
    return GraphIndex(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), "m")


NHWC, SWAP = [0, 3, 1, 2], [1, 0, 2, 3]


# (each answer differs from the default, the last axis)
@pytest.mark.parametrize("pre,shape,axis", [
    ([helper.make_node("Transpose", ["x"], ["t"], perm=SWAP)], [3, 2, 4, 4], 0),
    ([helper.make_node("Gelu", ["x"], ["r"]), helper.make_node("Transpose", ["r"], ["t"], perm=SWAP)], [3, 2, 4, 4], 0),
    ([helper.make_node("Div", ["x", "c"], ["d"]), helper.make_node("Transpose", ["d"], ["t"], perm=SWAP)], [3, 2, 4, 4], 0),
    ([helper.make_node("Transpose", ["x"], ["r"], perm=[0, 2, 3, 1]), helper.make_node("Transpose", ["r"], ["t"], perm=NHWC)],
     [2, 3, 4, 4], 1),
    ([helper.make_node("Identity", ["x"], ["t"])], [2, 3, 4, 4], 1),
    ([helper.make_node("Reshape", ["x", "s"], ["t"])], [2, 4, 1, 4], 2),
])
def test_input_axis_follows_the_axes_to_the_first_layer(pre, shape, axis):
    gi = _conv_model(pre, shape, channels=1 if 1 in shape else 3)
    assert input_axis(gi, find_layers(gi), "x", len(shape)) == axis


def test_input_axis_is_the_last_when_no_layer_is_reached():
    gi = _conv_model([helper.make_node("Transpose", ["x"], ["t"], perm=NHWC)], [2, 4, 3, 4])
    assert input_axis(gi, [], "x", 4) == 3


def test_reshape_of_repeat_kv_gives_each_copy_of_a_head_its_own_ids():
    """Grouped-query attention: kv [B, 2 heads, T, 2] -> unsqueeze, expand x2, reshape to 4 heads."""
    nodes = [helper.make_node("Unsqueeze", ["k", "a"], ["u"]), helper.make_node("Expand", ["u", "e"], ["x2"]),
             helper.make_node("Reshape", ["x2", "s"], ["y"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("k", F, [2, 2, 3, 2])],
                              [helper.make_tensor_value_info("y", F, None)],
                              initializer=[numpy_helper.from_array(np.array(v, np.int64), n) for n, v in
                                           {"a": [2], "e": [2, 2, 2, 3, 2], "s": [2, 4, 3, 2]}.items()])
    gi = GraphIndex(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), "m")
    table = UnitTable()
    heads_tu = TU(3, [table.add(f"k:{h}.{d}") for h in range(2) for d in range(2)], 4, grid=((1, 2, 1, True), (3, 2, 1, True)))
    p = Propagation(gi, [], {"k": heads_tu}, table)
    p.run()
    y = p.units["y"]
    assert y.grid[0][:2] == (1, 4)
    assert p.table.resolve(y.ids) == [f"k:{h}.{d}~rep{r}" for h in range(2) for r in range(2) for d in range(2)]
