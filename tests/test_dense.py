"""Dense surgery on models built with onnx.helper: pairing, remaps, strategies, removals."""
import numpy as np
import pytest
from onnx import numpy_helper

import onnx_surgery as S
from helpers import compare_shared, dense_model, set_units


def arrays(model):
    return {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}


@pytest.mark.parametrize("gemm", [True, False])
def test_added_inputs_preserve(gemm):
    old = dense_model([2, 8, 2], gemm=gemm, ids={"obs": ["v", "a"]}, seed=1)
    new = dense_model([4, 8, 2], gemm=gemm, ids={"obs": ["x", "v", "a", "w"]}, seed=2)
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    assert compare_shared(old, res.model, old_units=["v", "a"], new_units=["x", "v", "a", "w"]) < 1e-6
    w_old, w_new = arrays(old)["fc0.w"], arrays(res.model)["fc0.w"]
    if gemm:  # [out, in]: new columns 0 and 3 are zero, 1 and 2 are the old ones
        assert np.array_equal(w_new[:, 1:3], w_old) and not w_new[:, [0, 3]].any()
    else:
        assert np.array_equal(w_new[1:3], w_old) and not w_new[[0, 3]].any()


def test_permuted_inputs_copy_by_id():
    old = dense_model([3, 5, 2], ids={"obs": ["a", "b", "c"]}, seed=1)
    new = dense_model([3, 5, 2], ids={"obs": ["c", "a", "b"]}, seed=2)
    res = S.surgery(old, new)
    w_old, w_new = arrays(old)["fc0.w"], arrays(res.model)["fc0.w"]
    assert np.array_equal(w_new, w_old[:, [2, 0, 1]])
    assert compare_shared(old, res.model, old_units=["a", "b", "c"], new_units=["c", "a", "b"]) < 1e-6


def test_removed_units_copy_exactly_the_surviving_blocks():
    old = dense_model([4, 6, 3], ids={"obs": ["a", "b", "c", "d"], "q": ["l", "m", "r"]}, seed=1)
    new = dense_model([3, 4, 2], ids={"obs": ["d", "b", "a"], "q": ["r", "l"]}, seed=2)
    res = S.surgery(old, new)
    o, n = arrays(old), arrays(res.model)
    # hidden units 0..3 survive (positional), inputs d, b, a; outputs r, l
    assert np.array_equal(n["fc0.w"], o["fc0.w"][:4][:, [3, 1, 0]])
    assert np.array_equal(n["fc0.b"], o["fc0.b"][:4])
    assert np.array_equal(n["fc1.w"], o["fc1.w"][[2, 0]][:, :4])
    assert np.array_equal(n["fc1.b"], o["fc1.b"][[2, 0]])
    assert not res.plan.expected_preserved
    assert any("drops" in r for r in res.plan.reasons)
    d = res.plan.to_dict()
    assert {lp["id"]: lp["units"]["out"]["dropped"] for lp in d["layers"]} == {"fc0": 2, "fc1": 1}


def test_wider_hidden_preserves_and_new_outgoing_weights_are_zero():
    old = dense_model([4, 4, 4, 2], seed=1)
    new = dense_model([4, 16, 16, 2], seed=2)
    res = S.surgery(old, new)
    n = arrays(res.model)
    assert res.verification.preserved and res.plan.expected_preserved
    assert not n["fc1.w"][:, 4:].any() and not n["fc2.w"][:, 4:].any()
    # new hidden units keep the new model's own incoming weights
    assert np.array_equal(n["fc0.w"][4:], arrays(new)["fc0.w"][4:])


def test_keep_strategy_keeps_new_init_for_new_columns():
    old = dense_model([2, 8, 2], ids={"obs": ["v", "a"]}, seed=1)
    new = dense_model([4, 8, 2], ids={"obs": ["x", "v", "a", "w"]}, seed=2)
    res = S.surgery(old, new, init="keep")
    n, nw = arrays(res.model)["fc0.w"], arrays(new)["fc0.w"]
    assert np.array_equal(n[:, [0, 3]], nw[:, [0, 3]])
    assert np.array_equal(n[:, 1:3], arrays(old)["fc0.w"])
    assert not res.plan.expected_preserved


@pytest.mark.parametrize("mode", ["keep", "zero", "mean", "copy:1"])
def test_new_output_units(mode):
    old = dense_model([3, 6, 2], ids={"q": ["0", "1"]}, seed=1)
    new = dense_model([3, 6, 3], ids={"q": ["0", "1", "2"]}, seed=2)
    res = S.surgery(old, new, new_units=mode)
    o, n, fresh = arrays(old), arrays(res.model), arrays(new)
    row, bias = n["fc1.w"][2], n["fc1.b"][2]
    expect = {"keep": (fresh["fc1.w"][2], fresh["fc1.b"][2]), "zero": (0 * row, 0.0),
              "mean": (o["fc1.w"].mean(0), o["fc1.b"].mean()), "copy:1": (o["fc1.w"][1], o["fc1.b"][1])}[mode]
    np.testing.assert_allclose(row, expect[0], rtol=1e-6)
    np.testing.assert_allclose(bias, expect[1], rtol=1e-6)
    assert res.verification.preserved


def test_inserted_dense_layer_after_relu_is_identity():
    old = dense_model([4, 8, 2], names=["fc0", "head"], seed=1)
    new = dense_model([4, 8, 8, 2], names=["fc0", "mid", "head"], seed=2)
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    assert np.array_equal(arrays(res.model)["mid.w"], np.eye(8, dtype=np.float32))
    mid = next(lp for lp in res.plan.layers if lp.id == "mid")
    assert mid.status == "new" and mid.new.identity


def test_bias_created_where_old_has_one_and_new_none():
    old = dense_model([3, 5, 2], gemm=False, seed=1)
    new = dense_model([3, 5, 2], gemm=False, bias=False, seed=2)
    res = S.surgery(old, new)
    assert res.verification.preserved
    added = {t.name for t in res.model.graph.initializer} - {t.name for t in new.graph.initializer}
    assert len(added) == 2
    assert compare_shared(old, res.model, old_units=list("012"), new_units=list("012")) < 1e-6


def test_old_without_bias_new_with_bias_gets_zero_bias():
    old = dense_model([3, 5, 2], bias=False, seed=1)
    new = dense_model([3, 5, 2], seed=2)
    res = S.surgery(old, new)
    assert not arrays(res.model)["fc0.b"].any()
    assert res.verification.preserved


def test_inputs_are_never_modified(tmp_path):
    old = dense_model([2, 8, 2], ids={"obs": ["v", "a"]}, seed=1)
    new = dense_model([4, 8, 2], ids={"obs": ["x", "v", "a", "w"]}, seed=2)
    before = (old.SerializeToString(), new.SerializeToString())
    S.surgery(old, new)
    assert (old.SerializeToString(), new.SerializeToString()) == before


def test_plan_is_json_serialisable_and_names_statuses():
    import json
    old = dense_model([4, 8, 2], names=["a", "b"], seed=1)
    new = dense_model([4, 8, 8, 2], names=["a", "c", "b"], seed=2)
    d = json.loads(S.plan(old, new).to_json())
    assert {lp["id"]: lp["status"] for lp in d["layers"]} == {"a": "transferred", "c": "new", "b": "transferred"}
    old2 = dense_model([4, 8, 8, 2], names=["a", "gone", "b"], seed=1)
    d2 = S.plan(old2, dense_model([4, 8, 2], names=["a", "b"])).to_dict()
    assert any(lp["id"] == "gone" and lp["status"] == "removed" for lp in d2["layers"])


def test_unknown_op_on_unit_path_is_named():
    from onnx import helper
    m = dense_model([3, 4, 2], seed=1)
    relu = next(n for n in m.graph.node if n.op_type == "Relu")
    relu.op_type = "LpNormalization"
    with pytest.raises(S.SurgeryError, match="LpNormalization.*no rule"):
        S.plan(m, dense_model([3, 4, 2]))
    del helper


def test_unit_list_length_mismatch_is_an_error():
    m = set_units(dense_model([3, 4, 2]), obs=["a", "b"])
    with pytest.raises(S.SurgeryError, match="3 units along axis 1.*2 ids"):
        S.inspect(m)


def test_duplicate_unit_ids_are_an_error():
    m = set_units(dense_model([3, 4, 2]), obs=["a", "b", "a"])
    with pytest.raises(S.SurgeryError, match="listed twice"):
        S.inspect(m)


def test_no_layer_in_common():
    # by name alone nothing pairs; auto pairing places them by structure (tests/test_pairing.py)
    with pytest.raises(S.SurgeryError, match="no layer in common"):
        S.plan(dense_model([3, 4, 2], names=["a", "b"]), dense_model([3, 4, 2], names=["c", "d"]), pairing="names")


def test_gemm_scaling_change_is_initialised_not_copied():
    from onnx import helper as h
    old = dense_model([3, 4, 2], seed=1)
    new = dense_model([3, 4, 2], seed=2)
    gemm = next(n for n in new.graph.node if n.op_type == "Gemm")
    gemm.attribute.append(h.make_attribute("alpha", 2.0))
    lp = next(lp for lp in S.plan(old, new).layers if lp.id == "fc0")
    assert not lp.copy and "alpha" in " ".join(lp.notes)


def test_public_names_stay_functions_after_every_submodule_is_imported():
    import importlib
    import pkgutil
    import onnx_surgery
    for mod in pkgutil.iter_modules(onnx_surgery.__path__):
        if mod.name != "__main__":
            importlib.import_module(f"onnx_surgery.{mod.name}")
    for name in ("surgery", "plan", "inspect", "annotate", "verify_models", "load", "save", "covered_ops"):
        assert callable(getattr(onnx_surgery, name)) and not isinstance(getattr(onnx_surgery, name), type(onnx_surgery)), name
