"""Pairing layers by structure where names are missing, shifted or contradict the graph (issue 12).

Every surgery here is checked by the test's own onnxruntime comparison (helpers.compare_shared)."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]

import onnx_surgery as S  # noqa: E402
from helpers import compare_shared, forked_cli, keras_export, run, torch_export  # noqa: E402

warnings.filterwarnings("ignore")
TOL = 1e-5
OBS4 = [str(i) for i in range(4)]


def _paired(result) -> dict[str, tuple]:
    """new layer id -> (old layer id, paired_by) from the JSON report."""
    return {d["id"]: (d["source"], d["paired_by"]) for d in result.report()["layers"] if d["status"] == "transferred"}


def _dqn(arch, seed):
    from stable_baselines3 import DQN
    algo = DQN("MlpPolicy", "CartPole-v1", policy_kwargs=dict(net_arch=arch), seed=seed, device="cpu")
    with torch.no_grad():   # trained-looking biases, so that a wrong pair shows
        for p in algo.q_net.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return algo


@pytest.mark.parametrize("dynamo", [False, True], ids=["legacy", "dynamo"])
@pytest.mark.parametrize("route", ["torch.onnx", "converters.torch"])
def test_sb3_dqn_layer_insertion_raw_q_net(dynamo, route):
    """net_arch [8] -> [8, 8] renames the output layer q_net.2 to q_net.4 and gives q_net.2 to
    the inserted hidden layer: structure pairs old q_net.2 with new q_net.4."""
    from onnx_surgery.converters import torch as ct
    old, new = _dqn([8], 0), _dqn([8, 8], 1)
    x = torch.zeros(2, 4)
    if route == "torch.onnx":
        o, n = (torch_export(a.q_net, (x,), dynamo=dynamo) for a in (old, new))
    else:
        o, n = (ct.export(a.q_net.eval(), x, input_names=["obs"], output_names=["q"], dynamo=dynamo) for a in (old, new))
    r = S.surgery(o, n)
    pairs = _paired(r)
    assert pairs["q_net.4"] == ("q_net.2", "structure")
    assert "q_net.2" not in pairs
    assert compare_shared(o, r.model, old_units=OBS4, new_units=OBS4) < TOL
    assert r.verification.preserved
    if route == "converters.torch":   # back into the SB3 policy: the same Q values in torch
        ct.load_weights(new.q_net, r.model)
        obs = torch.randn(16, 4)
        with torch.no_grad():
            assert torch.allclose(new.q_net(obs), old.q_net(obs), atol=TOL)
        # by name alone (the old behaviour) the output layer pairs with the new hidden one
        bad = S.surgery(o, n, pairing="names")
        assert compare_shared(o, bad.model, old_units=OBS4, new_units=OBS4) > 1e-3
        assert not bad.plan.expected_preserved


def test_sb3_dqn_layer_insertion_converter_export(tmp_path):
    """The SB3 converter's export (its own layer names) pairs and preserves too."""
    from onnx_surgery.converters import sb3 as cs
    old, new = _dqn([8], 0), _dqn([8, 8], 1)
    o, n = cs.export(old), cs.export(new)
    r = S.surgery(o, n)
    obs_in = o.graph.input[0].name
    q = o.graph.output[0].name
    assert compare_shared(o, r.model, old_units=OBS4, new_units=OBS4, input_name=obs_in, out_old=q) < TOL
    assert r.verification.preserved


def _seq(sizes, seed):
    torch.manual_seed(seed)
    mods = []
    for i, (a, b) in enumerate(zip(sizes, sizes[1:])):
        mods.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            mods.append(nn.ReLU())
    return nn.Sequential(*mods).eval()


@pytest.mark.parametrize("dynamo", [False, True], ids=["legacy", "dynamo"])
def test_unnamed_sequential_middle_insertion(dynamo):
    """[4, 8, 8, 3] -> [4, 8, 8, 8, 3]: a layer inserted in the middle of an nn.Sequential
    shifts the names of every layer after it ("4" was the output layer, is now a hidden one)."""
    old, new = _seq([4, 8, 8, 3], 0), _seq([4, 8, 8, 8, 3], 1)
    x = torch.zeros(2, 4)
    o, n = torch_export(old, (x,), dynamo=dynamo), torch_export(new, (x,), dynamo=dynamo)
    r = S.surgery(o, n)
    pairs = _paired(r)
    assert pairs["6"][1] == "structure" and pairs["6"][0] == "4"
    assert pairs["0"] == ("0", "name") and pairs["2"] == ("2", "name")
    assert compare_shared(o, r.model, old_units=OBS4, new_units=OBS4) < TOL
    assert r.verification.preserved
    text = str(r.plan)
    assert "paired by" in text and "6 <- 4 (structure)" in text


def test_keras_default_names_into_torch_names():
    """Keras Dense layers named dense, dense_1, dense_2 (tf2onnx, no annotations) migrate into a
    torch module with its own names: nothing in common by name, everything by structure."""
    import keras
    keras.utils.clear_session()
    keras.utils.set_random_seed(0)
    inp = keras.Input((4,))
    x = keras.layers.Dense(8, activation="relu")(inp)
    x = keras.layers.Dense(8, activation="relu")(x)
    km = keras.Model(inp, keras.layers.Dense(3)(x))
    rng = np.random.default_rng(0)
    km.set_weights([rng.uniform(-0.5, 0.5, w.shape).astype(np.float32) for w in km.get_weights()])
    assert [layer.name for layer in km.layers[1:]] == ["dense", "dense_1", "dense_2"]
    o = keras_export(km, (4,))

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = nn.Linear(4, 8)
            self.trunk = nn.Linear(8, 8)
            self.head = nn.Linear(8, 3)

        def forward(self, obs):
            return self.head(torch.relu(self.trunk(torch.relu(self.encoder(obs)))))
    n = torch_export(Net(), (torch.zeros(2, 4),), dynamo=False)
    with pytest.raises(S.SurgeryError, match="no layer in common"):
        S.plan(o, n, pairing="names")
    r = S.surgery(o, n)
    pairs = _paired(r)
    assert {k: v[0] for k, v in pairs.items()} == {"encoder": "dense", "trunk": "dense_1", "head": "dense_2"}
    assert {v[1] for v in pairs.values()} == {"structure"}
    assert compare_shared(o, r.model, old_units=OBS4, new_units=OBS4) < TOL
    assert r.verification.preserved


class ActorCritic(nn.Module):
    """Two trunks: one feeds the action logits, the other the value. `swap` gives each trunk the
    other's attribute name (a refactor) without changing what it computes."""

    def __init__(self, swap=False, seed=0):
        super().__init__()
        torch.manual_seed(seed)
        pi = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 8), nn.Tanh())
        vf = nn.Sequential(nn.Linear(4, 6), nn.Tanh())
        self.swap = swap
        if swap:
            self.vf, self.pi = pi, vf
        else:
            self.pi, self.vf = pi, vf
        self.action_net = nn.Linear(8, 2)
        self.value_net = nn.Linear(6, 1)

    def forward(self, obs):
        policy_trunk, value_trunk = (self.vf, self.pi) if self.swap else (self.pi, self.vf)
        return self.action_net(policy_trunk(obs)), self.value_net(value_trunk(obs))


def test_actor_critic_swapped_trunk_names():
    old, new = ActorCritic(False, 0), ActorCritic(True, 1)
    with torch.no_grad():
        for p in old.parameters():
            p.add_(0.3)
    x = (torch.zeros(2, 4),)
    o = torch_export(old, x, dynamo=False, outputs=("action", "value"))
    n = torch_export(new, x, dynamo=False, outputs=("action", "value"))
    r = S.surgery(o, n)
    pairs = _paired(r)
    # new vf.* is the policy trunk (old pi.*), new pi.0 the value trunk (old vf.0)
    assert pairs["vf.0"] == ("pi.0", "structure") and pairs["vf.2"] == ("pi.2", "structure")
    assert pairs["pi.0"] == ("vf.0", "structure")
    for out in ("action", "value"):
        assert compare_shared(o, r.model, old_units=OBS4, new_units=OBS4, out_old=out) < TOL
    assert r.verification.preserved
    # by name, the trunks cross: the action changes
    bad = S.surgery(o, n, pairing="names")
    assert compare_shared(o, bad.model, old_units=OBS4, new_units=OBS4, out_old="action") > 1e-3


class TwoBranches(nn.Module):
    """Two parallel branches of the same shape, concatenated: nothing but the name tells them apart."""

    def __init__(self, names=("a", "b"), seed=0):
        super().__init__()
        torch.manual_seed(seed)
        self.names = names
        for nm in names:
            setattr(self, nm, nn.Linear(4, 8))
        self.head = nn.Linear(16, 2)

    def forward(self, obs):
        xs = [torch.relu(getattr(self, nm)(obs)) for nm in self.names]
        return self.head(torch.cat(xs, dim=-1))


def test_ambiguous_branches_stop_and_say_how_to_settle(tmp_path):
    o = torch_export(TwoBranches(("a", "b"), 0), (torch.zeros(2, 4),), dynamo=False)
    n = torch_export(TwoBranches(("left", "right"), 1), (torch.zeros(2, 4),), dynamo=False)
    po, pn, out = tmp_path / "old.onnx", tmp_path / "new.onnx", tmp_path / "out.onnx"
    onnx.save(o, po)
    onnx.save(n, pn)
    cmd = [po, pn, "-o", out]
    p = forked_cli(*cmd)
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip()
    assert "\n" not in line and "Traceback" not in line
    assert "ambiguous pairing" in line and "--pair a=left" in line and "annotate" in line and "--layer" in line
    assert not out.exists()
    # --pair settles it, either way round; the result preserves by our own comparison
    p = forked_cli(*cmd, "--pair", "a=right", "--pair", "b=left", "--report", tmp_path / "r.json")
    assert p.returncode == 0, p.stderr
    layers = {d["id"]: d for d in json.loads((tmp_path / "r.json").read_text())["layers"]}
    assert (layers["right"]["source"], layers["right"]["paired_by"]) == ("a", "manual")
    assert layers["right"]["pairing"] == "--pair a=right"
    assert layers["head"]["paired_by"] == "name"
    assert compare_shared(o, onnx.load(out), old_units=OBS4, new_units=OBS4) < TOL
    # and through the API
    r = S.surgery(o, n, pairs={"a": "left", "b": "right"})
    assert compare_shared(o, r.model, old_units=OBS4, new_units=OBS4) < TOL


def test_explicit_ids_win_over_structure():
    """A user's onnx_surgery.layer_id is law: annotate pairs old '2' (the output layer) with new '2'
    (a hidden layer) although the structure says otherwise; the plan says so and does not claim
    to preserve."""
    old, new = _seq([4, 8, 3], 0), _seq([4, 8, 8, 3], 1)
    x = torch.zeros(2, 4)
    o, n = torch_export(old, (x,), dynamo=False), torch_export(new, (x,), dynamo=False)
    o = S.annotate(o, layers={"2.weight": "mine"})
    n = S.annotate(n, layers={"2.weight": "mine"})
    r = S.surgery(o, n)
    assert _paired(r)["mine"] == ("mine", "id")
    assert not r.plan.expected_preserved
    assert S.surgery(o, n, pairing="ids").report()["pairing"] == "ids"


def test_pair_option_errors_are_one_line(tmp_path):
    o = torch_export(_seq([4, 8, 3], 0), (torch.zeros(2, 4),), dynamo=False)
    po = tmp_path / "old.onnx"
    onnx.save(o, po)
    for extra, msg in ((["--pair", "nope=0"], "no layer 'nope'"), (["--pair", "0"], "NAME=VALUE"),
                       (["--pairing", "sideways"], "invalid choice")):
        p = forked_cli(po, po, "--dry-run", *extra)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_onnx_helper_renamed_stack_pairs_by_structure():
    """Default names from weight names that were all renamed, with a layer removed: structure
    pairs the rest; the plan says the removal does not preserve."""
    from helpers import dense_model
    o = dense_model([4, 8, 8, 3], names=["a", "b", "c"])
    n = dense_model([4, 8, 3], names=["x", "y"], seed=3)
    r = S.surgery(o, n)
    assert {k: v for k, v in _paired(r).items()} == {"x": ("a", "structure"), "y": ("c", "structure")}
    assert not r.plan.expected_preserved
    assert run(r.model, {"obs": np.zeros((1, 4), np.float32)})["q"].shape == (1, 3)
