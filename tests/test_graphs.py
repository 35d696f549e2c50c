"""Non-sequential graphs from torch (both exporters): several inputs, fan-out trunks, residual
streams, tied weights (issue 8). Each preserving surgery is checked by the test's own comparison."""
import numpy as np
import pytest
import torch
from torch import nn

import onnx_surgery as S
from helpers import forked_cli, run, set_units, torch_export

EXPORTERS = [pytest.param(False, id="legacy"), pytest.param(True, id="dynamo")]


def _feeds(rng, shapes):
    return {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()}


class TwoInput(nn.Module):
    """A vector observation plus (in the new model) a goal input, concatenated."""

    def __init__(self, goal: bool):
        super().__init__()
        self.goal = goal
        self.enc = nn.Linear(4 + (2 if goal else 0), 8)
        self.head = nn.Linear(8, 2)

    def forward(self, obs, goal=None):
        x = torch.cat([obs, goal], 1) if self.goal else obs
        return self.head(torch.relu(self.enc(x)))


@pytest.mark.parametrize("dynamo", EXPORTERS)
def test_new_graph_input_starts_with_zero_influence(dynamo):
    torch.manual_seed(0)
    old = torch_export(TwoInput(False), (torch.zeros(2, 4),), dynamo=dynamo, inputs=("obs",))
    new = torch_export(TwoInput(True), (torch.zeros(2, 4), torch.zeros(2, 2)), dynamo=dynamo, inputs=("obs", "goal"))
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    ports = {p.name: p.status for p in res.plan.ports}
    assert ports["goal"] == "new" and ports["obs"] == "paired"
    x = _feeds(np.random.default_rng(0), {"obs": (16, 4)})
    a = run(old, x)["q"]
    b = run(res.model, {**x, "goal": np.random.default_rng(1).standard_normal((16, 2)).astype(np.float32)})["q"]
    np.testing.assert_allclose(a, b, atol=1e-5)   # the goal has zero weight: any value leaves the old output


class ActorCritic(nn.Module):
    """SB3-style: one observation fans out into separate policy and value trunks."""

    def __init__(self, n_obs, h, n_act):
        super().__init__()
        self.pi = nn.Sequential(nn.Linear(n_obs, h), nn.Tanh())
        self.vf = nn.Sequential(nn.Linear(n_obs, h), nn.Tanh())
        self.action_net = nn.Linear(h, n_act)
        self.value_net = nn.Linear(h, 1)

    def forward(self, obs):
        return self.action_net(self.pi(obs)), self.value_net(self.vf(obs))


@pytest.mark.parametrize("dynamo", EXPORTERS)
def test_actor_critic_trunks_get_the_same_observation_ids(dynamo):
    torch.manual_seed(0)
    ex = lambda n: (torch.zeros(2, n),)  # noqa: E731
    old = set_units(torch_export(ActorCritic(2, 8, 2), ex(2), dynamo=dynamo, outputs=("logits", "value")), obs=["v", "a"])
    new = set_units(torch_export(ActorCritic(4, 12, 3), ex(4), dynamo=dynamo, outputs=("logits", "value")), obs=["x", "v", "a", "w"])
    res = S.surgery(old, new)
    assert res.verification.preserved and res.plan.expected_preserved
    rng = np.random.default_rng(0)
    x_old = rng.standard_normal((8, 2)).astype(np.float32)
    x_new = np.zeros((8, 4), np.float32)
    x_new[:, 1:3] = x_old
    a, b = run(old, {"obs": x_old}), run(res.model, {"obs": x_new})
    np.testing.assert_allclose(a["value"], b["value"], atol=1e-5)
    np.testing.assert_allclose(a["logits"], b["logits"][:, :2], atol=1e-5)


class ResidualMLP(nn.Module):
    def __init__(self, n_in, width, blocks=2):
        super().__init__()
        self.embed = nn.Linear(n_in, width)
        self.blocks = nn.ModuleList(nn.Sequential(nn.Linear(width, 16), nn.ReLU(), nn.Linear(16, width)) for _ in range(blocks))
        self.head = nn.Linear(width, 2)

    def forward(self, x):
        h = self.embed(x)
        for b in self.blocks:
            h = h + b(h)
        return self.head(h)


@pytest.mark.parametrize("dynamo", EXPORTERS)
def test_residual_stream_widened_preserves(dynamo):
    torch.manual_seed(0)
    old = torch_export(ResidualMLP(3, 6), (torch.zeros(2, 3),), dynamo=dynamo)
    new = torch_export(ResidualMLP(3, 10), (torch.zeros(2, 3),), dynamo=dynamo)
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    x = _feeds(np.random.default_rng(0), {"obs": (16, 3)})
    np.testing.assert_allclose(run(old, x)["q"], run(res.model, x)["q"], atol=1e-5)
    # the stream: every block's output layer shares the embedding's unit ids
    new_layers = {lp.id: lp.new for lp in res.plan.layers if lp.new is not None}
    stream = new_layers["embed"].out_ids
    assert new_layers["blocks.0.2"].out_ids == stream and new_layers["blocks.1.2"].out_ids == stream


def test_residual_width_mismatch_names_the_node():
    from helpers import dense_model  # noqa: F401
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(0)
    w1 = numpy_helper.from_array(rng.standard_normal((3, 4)).astype(np.float32), "w1")
    w2 = numpy_helper.from_array(rng.standard_normal((3, 5)).astype(np.float32), "w2")
    g = helper.make_graph([helper.make_node("MatMul", ["x", "w1"], ["a"], name="m1"),
                           helper.make_node("MatMul", ["x", "w2"], ["b"], name="m2"),
                           helper.make_node("Add", ["a", "b"], ["y"], name="bad_add")], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", None])], [w1, w2])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    with pytest.raises(S.SurgeryError, match="bad_add.*4 and 5 units"):
        S.inspect(m)


class ResCNN(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.stem = nn.Conv2d(1, c, 3, padding=1)
        self.b1 = nn.Conv2d(c, c, 3, padding=1)
        self.b2 = nn.Conv2d(c, c, 3, padding=1)
        self.fc = nn.Linear(c, 2)

    def forward(self, x):
        h = torch.relu(self.stem(x))
        h = h + self.b2(torch.relu(self.b1(h)))
        return self.fc(h.mean((2, 3)))


@pytest.mark.parametrize("dynamo", EXPORTERS)
def test_resnet_style_cnn_widened_along_its_stream(dynamo):
    torch.manual_seed(0)
    old = torch_export(ResCNN(4), (torch.zeros(2, 1, 6, 6),), dynamo=dynamo)
    new = torch_export(ResCNN(7), (torch.zeros(2, 1, 6, 6),), dynamo=dynamo)
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    x = _feeds(np.random.default_rng(0), {"obs": (4, 1, 6, 6)})
    np.testing.assert_allclose(run(old, x)["q"], run(res.model, x)["q"], atol=1e-5)


class Tied(nn.Module):
    def __init__(self, vocab, dim):
        super().__init__()
        self.emb = nn.Embedding(vocab, dim)
        self.mix = nn.Linear(dim, dim)

    def forward(self, tokens):
        h = torch.tanh(self.mix(self.emb(tokens)))
        return h @ self.emb.weight.t()    # the output projection is the embedding table


def test_tied_embedding_and_output_projection():
    torch.manual_seed(0)
    ex = (torch.zeros(2, 3, dtype=torch.long),)
    old = torch_export(Tied(10, 4), ex, dynamo=False, inputs=("tokens",), outputs=("logits",))
    new = torch_export(Tied(10, 4), ex, dynamo=False, inputs=("tokens",), outputs=("logits",))
    res = S.surgery(old, new)
    assert res.verification.preserved
    tokens = np.random.default_rng(0).integers(0, 10, size=(4, 3)).astype(np.int64)
    np.testing.assert_allclose(run(old, {"tokens": tokens})["logits"], run(res.model, {"tokens": tokens})["logits"], atol=1e-5)


def test_plan_names_the_stream():
    torch.manual_seed(0)
    old = torch_export(ResidualMLP(3, 6), (torch.zeros(2, 3),), dynamo=False)
    new = torch_export(ResidualMLP(3, 10), (torch.zeros(2, 3),), dynamo=False)
    notes = S.plan(old, new).notes
    assert any("residual stream: layers embed, blocks.0.2, blocks.1.2 write the same 10 units; 4 are new" in n for n in notes)


def test_rename_pairs_differently_named_ports(tmp_path):
    torch.manual_seed(0)
    old = torch_export(TwoInput(True), (torch.zeros(2, 4), torch.zeros(2, 2)), dynamo=False, inputs=("obs", "goal"))
    new = torch_export(TwoInput(True), (torch.zeros(2, 4), torch.zeros(2, 2)), dynamo=False, inputs=("state", "target"))
    plan = S.plan(old, new, rename={"state": "obs", "target": "goal"})
    assert {p.name: (p.old_name, p.status) for p in plan.ports if p.kind == "input"} == \
        {"state": ("obs", "paired"), "target": ("goal", "paired")}
    unpaired = S.plan(old, new)
    assert {p.status for p in unpaired.ports if p.kind == "input"} == {"new", "removed"}
    import onnx
    onnx.save(old, tmp_path / "o.onnx")
    onnx.save(new, tmp_path / "n.onnx")
    r = forked_cli(tmp_path / "o.onnx", tmp_path / "n.onnx", "-o", tmp_path / "x.onnx",
                   "--rename", "state=obs", "--rename", "target=goal")
    assert r.returncode == 0 and "PRESERVED" in r.stdout, r.stderr


def test_removed_input_is_reported_and_its_weights_dropped():
    torch.manual_seed(0)
    old = torch_export(TwoInput(True), (torch.zeros(2, 4), torch.zeros(2, 2)), dynamo=False, inputs=("obs", "goal"))
    new = torch_export(TwoInput(False), (torch.zeros(2, 4),), dynamo=False, inputs=("obs",))
    plan = S.plan(old, new)
    assert any(p.name == "goal" and p.status == "removed" for p in plan.ports)
    enc = next(lp for lp in plan.layers if lp.id == "enc")
    assert enc.units["in"].dropped == 2 and not plan.expected_preserved


def test_rank_one_input_carries_no_units():
    """A per-sample flag (RecurrentPPO's episode_start) is not a feature axis."""
    class Flagged(nn.Module):
        def __init__(self, n):
            super().__init__()
            self.fc = nn.Linear(n, 2)

        def forward(self, obs, start):
            return self.fc(obs) * (1.0 - start).unsqueeze(1)
    old = torch_export(Flagged(3), (torch.zeros(2, 3), torch.zeros(2)), dynamo=False, inputs=("obs", "start"))
    new = torch_export(Flagged(4), (torch.zeros(2, 4), torch.zeros(2)), dynamo=False, inputs=("obs", "start"))
    res = S.surgery(old, new)
    assert S.inspect(old)["inputs"][1]["units"] is None
    assert res.verification.preserved
