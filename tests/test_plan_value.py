"""The plan is a frozen value: written to JSON and read back, it applies to the same bytes, and
nothing after planning can edit it (apply returns what it found in its own result)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import onnx
import pytest

from onnx_surgery.api import analyse_pair
from onnx_surgery.apply import apply_plan
from onnx_surgery.plan_value import Plan
from onnx_surgery.planner import make_plan

MODELS = Path(__file__).resolve().parent.parent / "models"
PAIRS = [
    ("cartpole_obs2", "cartpole_obs4"),
    ("cartpole_hidden4", "cartpole_hidden16"),
    ("cartpole_layers1", "cartpole_layers2"),
    ("acrobot_actions2", "acrobot_actions3"),
    ("lstm_obs2_h8", "lstm_obs4_h16"),
    ("mnist_4class", "mnist_6class"),
    ("titanic_in8", "titanic_in17"),
    ("entity_attn_old", "entity_attn_new"),
    ("gpt2_tiny", "gpt2_tiny_wide"),
]
# the options that put something of their own in the tensor plans: fills, clone shares and noise
OPTIONS = [{}, {"init": "clone", "noise": 0.01}, {"new_units": "mean"}, {"new_units": "zero"}]


def test_every_pair_in_models_is_covered():
    pairs = {p for pair in PAIRS for p in pair}
    assert {p.stem for p in MODELS.glob("*.onnx")} == pairs


def _applied(plan: Plan) -> dict[str, bytes]:
    out = onnx.ModelProto()
    out.CopyFrom(plan.new.model)
    apply_plan(plan, out)
    return {t.name: t.SerializeToString(deterministic=True) for t in out.graph.initializer}


@pytest.mark.parametrize("old,new", PAIRS, ids=[f"{a}->{b}" for a, b in PAIRS])
def test_a_plan_read_back_from_json_applies_to_the_same_bytes(old, new):
    old_v, new_v = analyse_pair(MODELS / f"{old}.onnx", MODELS / f"{new}.onnx")
    for opts in OPTIONS:
        plan = make_plan(old_v, new_v, **opts)
        text = plan.to_json()
        back = Plan.from_json(text, old_v, new_v)
        assert back.to_json() == text, opts
        assert back.to_dict() == plan.to_dict(), opts
        assert plan.tensors, "every pair has initializers to plan"
        got, want = _applied(back), _applied(plan)
        assert got.keys() == want.keys()
        for name in want:
            assert got[name] == want[name], (opts, name)
        assert plan.to_json() == text, "apply must not change the plan it reads"


def test_the_plan_and_its_parts_are_frozen():
    old_v, new_v = analyse_pair(MODELS / "cartpole_hidden4.onnx", MODELS / "cartpole_hidden16.onnx")
    plan = make_plan(old_v, new_v, init="clone")
    lp = next(lp for lp in plan.layers if lp.status == "transferred")
    tp = next(t for t in plan.tensors if t.maps is not None)
    for obj, field in ((plan, "expected_preserved"), (plan, "reasons"), (lp, "status"), (lp, "out_map"),
                       (lp.slots[0], "new_tensor"), (lp.units["out"], "copied"), (tp, "maps"), (tp, "name"),
                       (plan.ports[0], "status")):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(obj, field, None)
    with pytest.raises(TypeError):
        lp.units["out"] = None
    with pytest.raises(AttributeError):
        plan.reasons.append("x")
    for arr in (lp.out_map, lp.in_map, tp.maps[0]):
        assert isinstance(arr, np.ndarray)
        with pytest.raises(ValueError):
            arr[0] = 0


def test_apply_reports_what_it_found_in_its_own_result():
    old_v, new_v = analyse_pair(MODELS / "cartpole_obs2.onnx", MODELS / "cartpole_obs4.onnx")
    plan = make_plan(old_v, new_v)
    out = onnx.ModelProto()
    out.CopyFrom(new_v.model)
    applied = apply_plan(plan, out)
    assert isinstance(applied.notes, list)
    assert applied.plan.to_json() == plan.to_json()   # nothing found: the same value
    amended = plan.amended(reasons=("a later phase moved the function",))
    assert not amended.expected_preserved and amended.reasons[-1] == "a later phase moved the function"
    assert plan.reasons == () or "a later phase moved the function" not in plan.reasons


def test_a_tensor_apply_creates_is_named_in_the_results_plan_and_the_planned_one_is_unchanged():
    from helpers import dense_model

    import onnx_surgery as S

    old = dense_model([3, 5, 2], gemm=False, seed=1)
    new = dense_model([3, 5, 2], gemm=False, bias=False, seed=2)
    old_v, new_v = analyse_pair(old, new)
    plan = make_plan(old_v, new_v)
    made = [t for t in plan.tensors if t.create]
    assert len(made) == 2 and all(t.name == "" and t.maps is not None for t in made)
    out = onnx.ModelProto()
    out.CopyFrom(new_v.model)
    applied = apply_plan(plan, out)
    names = {t.name for t in applied.plan.tensors if t.create}
    assert "" not in names and names <= {t.name for t in out.graph.initializer}
    assert all(t.name == "" for t in plan.tensors if t.create)
    res = S.surgery(old, new)
    created = [s["new"] for lp in res.report()["layers"] for s in lp["tensors"] if s["created"]]
    assert len(created) == 2 and None not in created
