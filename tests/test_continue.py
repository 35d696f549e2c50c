"""Issue 14: init levers (onnx_surgery.perturb), optimiser-state remapping (onnx_surgery.remap_state),
and continuing an SB3 agent after the surgery (converters.sb3.load_weights(..., continue_from=old))."""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

ROOT = Path(__file__).resolve().parents[1]
from helpers import compare_shared, dense_model, forked_cli, run  # noqa: E402

import onnx_surgery  # noqa: E402
from onnx_surgery.errors import SurgeryError  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402

from onnx_surgery.converters import ConversionError  # noqa: E402
from onnx_surgery.converters import sb3 as cs  # noqa: E402

warnings.filterwarnings("ignore")
OLD_IN, NEW_IN = ["v", "a"], ["x", "v", "a", "w"]
ACTS = ["left", "right"]


def mlp_pair():
    """Old 2-8-2, new 4-12-2: new inputs x, w and 4 new hidden units."""
    old = dense_model([2, 8, 2], ids={"obs": OLD_IN, "q": ACTS}, seed=0)
    new = dense_model([4, 12, 2], ids={"obs": NEW_IN, "q": ACTS}, seed=1)
    return old, new


def inits(model) -> dict:
    return {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}


# ------------------------------------------------------------------ levers


def test_small_random_moves_the_function_within_the_tolerance():
    old, new = mlp_pair()
    base = onnx_surgery.surgery(old, new).model
    res = onnx_surgery.surgery(old, new, perturb="small:0.05")
    got = res.model
    info = res.perturbation
    assert info["mode"] == "small" and 0 < info["max_abs_change"] <= 0.05
    # our own check, with every input unit active (the new ones too): moved, but by at most the tolerance
    x = np.random.default_rng(5).standard_normal((64, 4)).astype(np.float32)
    d = np.abs(run(got, {"obs": x})["q"] - run(base, {"obs": x})["q"]).max()
    assert 0 < d <= 0.05 * 1.5   # other samples than the tool's: the same scale, not the same maximum
    # only the positions preserve zeroes changed: fc0's columns of x and w, fc1's columns of new units
    a, b = inits(base), inits(got)
    changed = a["fc0.w"] != b["fc0.w"]
    assert changed[:, [0, 3]].all() and not changed[:, [1, 2]].any()
    assert np.all(a["fc0.w"][:, [0, 3]] == 0)
    assert np.array_equal(a["fc0.b"], b["fc0.b"])
    hidden_new = np.flatnonzero(np.all(a["fc1.w"] == 0, axis=0))
    assert len(hidden_new) == 4 and np.all(b["fc1.w"][:, hidden_new] != 0)
    assert res.report()["perturbation"]["mode"] == "small"


def test_small_random_with_an_inserted_layer():
    """A new layer has no source tensor: its init is its own (identity under preserve), nothing of it
    is zeroed; perturb small used to fail reshaping its empty mask (cartpole_layer's cand_small)."""
    old, new = onnx.load(ROOT / "models" / "cartpole_layers1.onnx"), onnx.load(ROOT / "models" / "cartpole_layers2.onnx")
    base = onnx_surgery.surgery(old, new)
    res = onnx_surgery.surgery(old, new, perturb="small:0.1")
    # no new inputs or units: preserve zeroed nothing, so there is nothing to perturb, and it says so
    assert res.perturbation["mode"] == "small" and res.perturbation["positions"] == 0
    assert "nothing to perturb" in res.perturbation["note"] and res.verification.preserved
    a, b = inits(base.model), inits(res.model)
    from onnx_surgery.remap import sources

    srcs = sources(res.plan)
    fresh = [n for n, s in srcs.items() if not s.old_tensor]
    assert fresh, "the pair should have a new layer"
    for n in fresh:   # the inserted layer keeps the surgery's init
        assert np.array_equal(a[n], b[n]) and not srcs[n].zeroed().any() and not srcs[n].copied().any()
    name = old.graph.input[0].name
    x = np.random.default_rng(0).standard_normal((32, 4)).astype(np.float32)
    out = old.graph.output[0].name
    np.testing.assert_allclose(run(res.model, {name: x})[out], run(old, {name: x})[out], atol=1e-5)


def test_shrink_and_perturb_is_a_mix_of_the_copy_and_the_new_init():
    old, new = mlp_pair()
    base = inits(onnx_surgery.surgery(old, new).model)
    res = onnx_surgery.surgery(old, new, perturb="shrink:0.5:0.1")
    got, own = inits(res.model), inits(new)
    for name in ("fc0.w", "fc0.b", "fc1.w", "fc1.b"):
        np.testing.assert_allclose(got[name], 0.5 * base[name] + 0.1 * own[name], rtol=1e-6, atol=1e-7)
    assert not res.plan.expected_preserved and not res.verification.preserved
    assert compare_shared(old, res.model, old_units=OLD_IN, new_units=NEW_IN) > 1e-3
    assert any("shrink" in n for n in res.notes)


def test_perturb_bad_specs():
    old, new = mlp_pair()
    for bad in ("noise", "small:x", "small:0", "shrink:1:2:3", "shrink:-1"):
        with pytest.raises(SurgeryError):
            onnx_surgery.surgery(old, new, perturb=bad)


def test_perturb_command(tmp_path):
    old, new = mlp_pair()
    onnx.save(old, tmp_path / "old.onnx")
    onnx.save(new, tmp_path / "new.onnx")
    out = tmp_path / "out.onnx"
    cmd = [tmp_path / "old.onnx", tmp_path / "new.onnx", "-o", out]
    p = forked_cli(*cmd, "--perturb", "small:0.02")
    assert p.returncode == 0, p.stderr
    assert "perturb small" in p.stdout
    x = np.random.default_rng(1).standard_normal((32, 4)).astype(np.float32)
    base = onnx_surgery.surgery(old, new).model
    assert 0 < np.abs(run(onnx.load(out), {"obs": x})["q"] - run(base, {"obs": x})["q"]).max() <= 0.03
    bad = forked_cli(*cmd, "--perturb", "wobble")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr


def test_remap_state_moves_old_arrays_like_the_weights():
    old, new = mlp_pair()
    res = onnx_surgery.surgery(old, new)
    o = inits(old)
    state = {k: np.arange(v.size, dtype=np.float32).reshape(v.shape) + 1 for k, v in o.items()}
    moved = onnx_surgery.remap_state(res.plan, state)
    w_old, w_new = inits(old)["fc0.w"], inits(res.model)["fc0.w"]
    # wherever the surgery copied a weight, the state array was copied from the same old position
    src = {float(v): i for i, v in np.ndenumerate(w_old)}
    for idx, v in np.ndenumerate(w_new):
        if float(v) in src and v != 0:
            assert moved["fc0.w"][idx] == state["fc0.w"][src[float(v)]]
    assert np.all(moved["fc0.w"][:, [0, 3]] == 0)          # new inputs: no history
    assert np.count_nonzero(moved["fc0.w"]) == state["fc0.w"].size
    assert np.count_nonzero(moved["fc1.w"]) == state["fc1.w"].size and moved["fc1.w"].shape == (2, 12)
    np.testing.assert_array_equal(res.remap_like("fc1.b", state["fc1.b"]), moved["fc1.b"])
    with pytest.raises(SurgeryError):
        res.remap_like("fc1.b", np.zeros(5))
    with pytest.raises(SurgeryError):
        res.remap_like("nope", state["fc1.b"])


# ------------------------------------------------------------------ SB3 continue


class Select(gym.ObservationWrapper):
    def __init__(self, env, idx):
        super().__init__(env)
        self.idx = list(idx)
        box = env.observation_space
        self.observation_space = gym.spaces.Box(box.low[self.idx], box.high[self.idx], dtype=np.float32)

    def observation(self, obs):
        return obs[self.idx].astype(np.float32)


class Actions(gym.ActionWrapper):
    def __init__(self, env, actions):
        super().__init__(env)
        self.actions = list(actions)
        self.action_space = gym.spaces.Discrete(len(self.actions))

    def action(self, a):
        return self.actions[int(a)]


HP = dict(learning_starts=50, buffer_size=1000, batch_size=16, exploration_fraction=0.5, train_freq=1,
          target_update_interval=50, device="cpu")
CP_NAMES = ["x", "v", "a", "w"]


def cartpole_pair(steps=300):
    old = DQN("MlpPolicy", Select(gym.make("CartPole-v1"), [1, 2]), policy_kwargs=dict(net_arch=[8]), seed=0,
              **dict(HP, exploration_fraction=2.0))   # still exploring at the end: the rate must continue
    old.learn(steps)
    new = DQN("MlpPolicy", gym.make("CartPole-v1"), policy_kwargs=dict(net_arch=[16]), seed=1, **HP)
    mo = cs.export(old, None, obs_units=["v", "a"], action_units=ACTS, dynamo=False)
    mn = cs.export(new, None, obs_units=CP_NAMES, action_units=ACTS, dynamo=False)
    return old, new, onnx_surgery.surgery(mo, mn)


@pytest.fixture(scope="module")
def carried():
    old, new, res = cartpole_pair()
    done = cs.load_weights(new, res, continue_from=old, optimizer=True, exploration=True, counters=True,
                           replay_buffer=True)
    return old, new, res, done


def test_continue_carries_the_adam_moments_through_the_plan(carried):
    old, new, res, done = carried
    po, pn = dict(old.q_net.named_parameters()), dict(new.q_net.named_parameters())
    assert len(done["optimizer"]["carried"]) == len(pn) == 4 and not done["optimizer"]["fresh"]
    so, sn = old.policy.optimizer.state, new.policy.optimizer.state
    for k in ("exp_avg", "exp_avg_sq"):
        a, b = so[po["q_net.0.weight"]][k], sn[pn["q_net.0.weight"]][k]
        assert b.shape == (16, 4) and a.shape == (8, 2)
        # the surgery put old hidden unit i at a new position: the moments follow it
        w_old, w_new = po["q_net.0.weight"].detach().numpy(), pn["q_net.0.weight"].detach().numpy()
        rows = [int(np.flatnonzero(np.all(w_new[:, 1:3] == w_old[i], axis=1))[0]) for i in range(8)]
        assert torch.equal(b[rows][:, 1:3], a)
        assert torch.count_nonzero(b[:, [0, 3]]) == 0                       # new observations: zero
        assert torch.count_nonzero(b[[r for r in range(16) if r not in rows]]) == 0   # new hidden units: zero
        a2, b2 = so[po["q_net.2.weight"]][k], sn[pn["q_net.2.weight"]][k]
        assert torch.equal(b2[:, rows], a2)
    assert float(sn[pn["q_net.0.weight"]]["step"]) == float(so[po["q_net.0.weight"]]["step"]) > 0


def test_continue_carries_buffer_exploration_and_counters(carried):
    old, new, res, done = carried
    ob, nb = old.replay_buffer, new.replay_buffer
    n = ob.pos
    assert done["replay_buffer"]["transitions"] == n == 300 and nb.pos == n
    np.testing.assert_array_equal(nb.observations[:n, 0, 1:3], ob.observations[:n, 0])   # shared features
    assert not nb.observations[:n, 0][:, [0, 3]].any()                                  # new ones zero
    np.testing.assert_array_equal(nb.next_observations[:n, 0, 1:3], ob.next_observations[:n, 0])
    np.testing.assert_array_equal(nb.actions[:n], ob.actions[:n])
    np.testing.assert_array_equal(nb.rewards[:n], ob.rewards[:n])
    np.testing.assert_array_equal(nb.dones[:n], ob.dones[:n])
    assert new.learning_starts == 0
    # exploration continues from the old agent's rate, no restart at 1.0
    assert 0.05 < old.exploration_rate < 1.0
    assert new.exploration_rate == pytest.approx(old.exploration_rate)
    assert new.exploration_schedule(1.0) == pytest.approx(old.exploration_rate)
    assert new.num_timesteps == old.num_timesteps == 300 and new._n_updates == old._n_updates > 0
    # and training goes on from there (Adam on the carried moments, sampling the carried buffer)
    new.learn(20, reset_num_timesteps=False)
    assert new.num_timesteps == 320 and new.replay_buffer.pos == 320


def test_continue_parts_are_switchable_and_errors():
    old, new, res = cartpole_pair(steps=100)
    done = cs.load_weights(new, res, continue_from=old, optimizer=False, exploration=False, counters=False,
                           replay_buffer=False)
    assert set(done) == {"loaded"}
    assert len(new.policy.optimizer.state) == 0 and new.replay_buffer.pos == 0 and not new.replay_buffer.full
    assert new.exploration_schedule(1.0) == 1.0 and new.num_timesteps == 0
    # the weights are the surgery's: our own comparison of old and new Q-values on shared observations
    x = np.random.default_rng(0).standard_normal((16, 2)).astype(np.float32)
    xn = np.zeros((16, 4), np.float32)
    xn[:, 1:3] = x
    with torch.no_grad():
        np.testing.assert_allclose(new.q_net(torch.from_numpy(xn)).numpy(), old.q_net(torch.from_numpy(x)).numpy(),
                                   atol=1e-5)
    with pytest.raises(ConversionError, match="Result"):
        cs.load_weights(new, res.model, continue_from=old)
    with pytest.raises(ConversionError, match="unknown part"):
        cs.load_weights(new, res, continue_from=old, buffer=True)


def test_continue_drops_transitions_of_removed_actions():
    hp = dict(HP, learning_starts=10_000)   # collect only
    old = DQN("MlpPolicy", gym.make("Acrobot-v1"), policy_kwargs=dict(net_arch=[8]), seed=0, **hp)
    old.learn(200)
    new = DQN("MlpPolicy", Actions(gym.make("Acrobot-v1"), [2, 0]), policy_kwargs=dict(net_arch=[8]), seed=1, **hp)
    obs = ["c1", "s1", "c2", "s2", "w1", "w2"]
    mo = cs.export(old, None, obs_units=obs, action_units=["neg", "zero", "pos"], dynamo=False)
    mn = cs.export(new, None, obs_units=obs, action_units=["pos", "neg"], dynamo=False)
    res = onnx_surgery.surgery(mo, mn)
    done = cs.load_weights(new, res, continue_from=old, replay_buffer=True)
    a_old = old.replay_buffer.actions[:200, 0, 0].astype(int)
    kept = a_old != 1
    assert done["replay_buffer"]["dropped_actions"] == int((~kept).sum()) > 0
    n = int(kept.sum())
    assert new.replay_buffer.pos == n
    # old action 2 (pos) is new action 0, old 0 (neg) is new 1
    np.testing.assert_array_equal(new.replay_buffer.actions[:n, 0, 0].astype(int),
                                  np.where(a_old[kept] == 2, 0, 1))
    np.testing.assert_array_equal(new.replay_buffer.observations[:n, 0], old.replay_buffer.observations[:200, 0][kept])
    np.testing.assert_array_equal(new.replay_buffer.rewards[:n], old.replay_buffer.rewards[:200][kept])


def test_continue_path_end_to_end_smoke(tmp_path):
    """CI smoke: the experiments' recipe variant (surgery, continue, train, evaluate) on a tiny budget
    through python -m experiments' own runner, and its confirmation table in the report."""
    saved = os.environ.get("ONNX_SURGERY_EXPERIMENTS_RESULTS")
    os.environ["ONNX_SURGERY_EXPERIMENTS_RESULTS"] = str(tmp_path)
    try:
        from experiments.cli import run_all
        from experiments.report import write_report

        lines: list[str] = []
        results = run_all(["cartpole_obs"], [10], 0.05, jobs=1,
                          variants=["recipe", "cand_keep_opt", "scratch", "keep"], log=lines.append)
        report = Path(write_report(0.05)).read_text()
    finally:
        if saved is None:
            os.environ.pop("ONNX_SURGERY_EXPERIMENTS_RESULTS", None)
        else:
            os.environ["ONNX_SURGERY_EXPERIMENTS_RESULTS"] = saved
    by = {r["variant"]: r for r in results}
    assert set(by) == {"old", "recipe", "cand_keep_opt", "scratch", "keep"} and \
        all(r["status"] == "ok" for r in by.values()), {v: r.get("error") for v, r in by.items()}
    from onnx_surgery.converters.sb3_continue import RECIPE

    # the recipe carries what RECIPE says; the candidate carries every part but the counters
    assert set(by["recipe"]["carried"]) == {k for k, v in RECIPE.items() if v}
    full = by["cand_keep_opt"]["carried"]
    assert full["replay_buffer"]["transitions"] > 0 and full["exploration"]["start"] < 1.0
    assert full["optimizer"]["carried"] and not full["optimizer"]["fresh"]
    from onnx_surgery.converters.sb3_continue import RECIPE_SURGERY

    assert by["recipe"]["surgery"]["init"] == RECIPE_SURGERY["init"]
    want_mode = RECIPE_SURGERY["perturb"].split(":")[0] if RECIPE_SURGERY["perturb"] else None
    assert (by["recipe"]["surgery"]["perturb"] or {}).get("mode") == want_mode
    assert by["cand_keep_opt"]["surgery"]["init"] == "keep"
    for v in ("recipe", "cand_keep_opt"):
        assert len(by[v]["eval_returns"]) == len(by["scratch"]["eval_returns"])
    assert "Recipe against scratch, 1 confirmation seeds" in report
    assert (tmp_path / "cartpole_obs@scale0.05_recipe.png").exists()
