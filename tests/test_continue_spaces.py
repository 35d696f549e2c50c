"""Issue 14, the continue path across changed spaces: converters.sb3.load_weights(new, result,
continue_from=old, replay_buffer=True) with a changed Box action space (SAC, TD3), Dict observations
(DictReplayBuffer), image observations, and PPO's log_std (outside the graph) carried by action unit.

Slow (about 2 minutes at load 13): each case builds and steps SB3 agents (SAC, TD3 with their
critics, CNN policies) to fill a replay buffer before the surgery and the continue path."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from gymnasium import spaces

import onnx_surgery
from stable_baselines3 import DQN, PPO, SAC, TD3

from onnx_surgery.converters import ConversionError
from onnx_surgery.converters import sb3 as cs
from toy_env import Toy

warnings.filterwarnings("ignore")


def vec(n):
    return spaces.Box(-1.0, 1.0, (n,), np.float32)


def image(channels):  # 36x36 is the smallest image NatureCNN takes
    return spaces.Box(0, 255, (36, 36, channels), np.uint8)


OFF = dict(buffer_size=400, batch_size=8, train_freq=1, device="cpu")
OLD_ACTS, NEW_ACTS = ["a", "b", "c"], ["c", "a", "d", "e"]   # b removed, d and e new


def surgery(old, new, old_kw, new_kw):
    return onnx_surgery.surgery(cs.export(old, None, dynamo=False, **old_kw),
                                cs.export(new, None, dynamo=False, **new_kw))


def weights(algo):
    return {k: v.detach().clone() for k, v in algo.policy.state_dict().items()}


# ------------------------------------------------------------------ Box action space


@pytest.mark.parametrize("algo", [SAC, TD3])
def test_box_actions_mapped_by_unit_ids(algo):
    hp = dict(OFF, policy_kwargs=dict(net_arch=[8]))
    old = algo("MlpPolicy", Toy(vec(3), vec(3)), seed=0, learning_starts=10_000, **hp)
    old.learn(120)                                   # collects only: uniform actions in [-1, 1]
    new = algo("MlpPolicy", Toy(vec(3), vec(4)), seed=1, learning_starts=100, **hp)
    res = surgery(old, new, dict(action_units=OLD_ACTS), dict(action_units=NEW_ACTS))
    done = cs.load_weights(new, res, continue_from=old, replay_buffer=True)
    ob, nb, n = old.replay_buffer, new.replay_buffer, 120
    assert done["replay_buffer"]["transitions"] == n and nb.pos == n and done["replay_buffer"]["dropped_actions"] == 0
    assert done["replay_buffer"]["action_columns"] == {"carried": 2, "new": 2, "dropped": 1}
    a_old, a_new = ob.actions[:n, 0], nb.actions[:n, 0]
    assert np.all(a_old != 0)
    np.testing.assert_array_equal(a_new[:, 0], a_old[:, 2])          # c
    np.testing.assert_array_equal(a_new[:, 1], a_old[:, 0])          # a
    assert not a_new[:, 2:].any()                                     # d, e: the middle of [-1, 1]
    assert not np.isin(a_old[:, 1], a_new).any()                      # b's column is gone
    np.testing.assert_array_equal(nb.observations[:n], ob.observations[:n])
    np.testing.assert_array_equal(nb.next_observations[:n], ob.next_observations[:n])
    np.testing.assert_array_equal(nb.rewards[:n], ob.rewards[:n])
    np.testing.assert_array_equal(nb.dones[:n], ob.dones[:n])
    assert new.learning_starts == 0
    new.learn(30, reset_num_timesteps=False)                          # trains on the carried buffer
    assert nb.pos == n + 30 and new._n_updates > 0


def test_box_actions_without_paired_ids_are_refused():
    hp = dict(OFF, learning_starts=10_000, policy_kwargs=dict(net_arch=[8]))
    old = TD3("MlpPolicy", Toy(vec(3), vec(3)), seed=0, **hp)
    old.learn(20)
    new = TD3("MlpPolicy", Toy(vec(3), vec(4)), seed=1, **hp)
    mo = cs.export(old, None, action_units=OLD_ACTS, dynamo=False)
    mn = cs.export(new, None, action_units=NEW_ACTS, dynamo=False)
    for o in mo.graph.output:   # an old model from elsewhere, its action output named "mu": nothing to pair by
        if o.name == "action":
            o.name = "mu"
    for node in mo.graph.node:
        node.output[:] = ["mu" if x == "action" else x for x in node.output]
    for m in mo.metadata_props:
        if m.key == "onnx_surgery.units.action":
            m.key = "onnx_surgery.units.mu"
    res = onnx_surgery.surgery(mo, mn)
    before = weights(new)
    with pytest.raises(ConversionError, match=r"^continue_from: the action space changed size \(3 -> 4\) and "
                                              r"the surgery paired no port with unit ids to match them by$"):
        cs.load_weights(new, res, continue_from=old, replay_buffer=True)
    assert new.replay_buffer.pos == 0 and all(torch.equal(v, weights(new)[k]) for k, v in before.items())


# ------------------------------------------------------------------ Dict observations


def test_dict_observations_mapped_key_by_key():
    old_space = spaces.Dict({"gone": vec(1), "img": image(1), "pos": vec(2)})
    new_space = spaces.Dict({"extra": vec(2), "img": image(1), "pos": vec(3)})
    hp = dict(OFF, learning_starts=10_000, policy_kwargs=dict(net_arch=[8]))
    old = DQN("MultiInputPolicy", Toy(old_space, spaces.Discrete(2)), seed=0, **hp)
    old.learn(100)
    new = DQN("MultiInputPolicy", Toy(new_space, spaces.Discrete(2)), seed=1, **hp)
    res = surgery(old, new, dict(obs_units={"pos": ["x", "y"], "gone": ["g"]}),
                  dict(obs_units={"pos": ["y", "z", "x"], "extra": ["e0", "e1"]}))
    done = cs.load_weights(new, res, continue_from=old, replay_buffer=True)["replay_buffer"]
    assert done["transitions"] == 100 and done["dropped_keys"] == ["obs.gone"]
    assert done["observations"] == {"obs.extra": {"carried": 0, "new": 2}, "obs.img": {"carried": 1, "new": 0},
                                    "obs.pos": {"carried": 2, "new": 1}}
    ob, nb, n = old.replay_buffer, new.replay_buffer, 100
    assert set(nb.observations) == {"extra", "img", "pos"}
    for o, b in ((ob.observations, nb.observations), (ob.next_observations, nb.next_observations)):
        assert np.all(o["pos"][:n] != 0)
        np.testing.assert_array_equal(b["pos"][:n, :, 0], o["pos"][:n, :, 1])    # y
        np.testing.assert_array_equal(b["pos"][:n, :, 2], o["pos"][:n, :, 0])    # x
        assert not b["pos"][:n, :, 1].any() and not b["extra"][:n].any()         # z and the new key: zero
        assert b["img"].dtype == np.uint8 and o["img"][:n].any()
        np.testing.assert_array_equal(b["img"][:n], o["img"][:n])                # the image as it was
    np.testing.assert_array_equal(nb.actions[:n], ob.actions[:n])
    np.testing.assert_array_equal(nb.rewards[:n], ob.rewards[:n])
    new.learn(20, reset_num_timesteps=False)
    assert nb.pos == n + 20

    # a Box agent continued as a Dict one: no key to map the stored observations by
    boxed = DQN("MlpPolicy", Toy(vec(2), spaces.Discrete(2)), seed=0, **hp)
    boxed.learn(10)
    res2 = surgery(boxed, new, {}, {})
    with pytest.raises(ConversionError, match=r"^continue_from: the observation space changed between a Dict "
                                              r"and a Box; the replay buffer cannot be carried$"):
        cs.load_weights(new, res2, continue_from=boxed, replay_buffer=True)


# ------------------------------------------------------------------ images


def test_image_observations_copied_or_mapped_by_channel():
    hp = dict(OFF, learning_starts=10_000, policy_kwargs=dict(net_arch=[8], features_extractor_kwargs=dict(features_dim=8)))
    old = DQN("CnnPolicy", Toy(image(1), spaces.Discrete(3)), seed=0, **hp)
    old.learn(100)
    ob, n = old.replay_buffer, 100
    a_old = ob.actions[:n, 0, 0].astype(int)
    kept = a_old != 1                                   # action "s" is gone in both new agents
    acts = dict(action_units=["l", "s", "r"])
    # only the actions changed: the images are copied as they are
    same = DQN("CnnPolicy", Toy(image(1), spaces.Discrete(2)), seed=1, **hp)
    done = cs.load_weights(same, surgery(old, same, acts, dict(action_units=["r", "l"])), continue_from=old,
                           replay_buffer=True)["replay_buffer"]
    k = int(kept.sum())
    assert done["dropped_actions"] == n - k > 0 and same.replay_buffer.pos == k
    assert done["observations"] == {"obs": {"carried": 1, "new": 0}}
    assert ob.observations[:n].any()
    np.testing.assert_array_equal(same.replay_buffer.observations[:k], ob.observations[:n][kept])
    np.testing.assert_array_equal(same.replay_buffer.next_observations[:k], ob.next_observations[:n][kept])
    np.testing.assert_array_equal(same.replay_buffer.actions[:k, 0, 0].astype(int), np.where(a_old[kept] == 2, 0, 1))
    same.learn(20, reset_num_timesteps=False)
    assert same.replay_buffer.pos == k + 20
    # a stacked frame added (channel "prev" before "now"): the old frame goes to its channel, the new one is 0
    more = DQN("CnnPolicy", Toy(image(2), spaces.Discrete(2)), seed=1, **hp)
    res = surgery(old, more, dict(acts, obs_units=["now"]), dict(action_units=["r", "l"], obs_units=["prev", "now"]))
    done = cs.load_weights(more, res, continue_from=old, replay_buffer=True)["replay_buffer"]
    assert done["observations"] == {"obs": {"carried": 1, "new": 1}}
    got = more.replay_buffer.observations[:k]                           # [k, 1, C, H, W], channel-first
    np.testing.assert_array_equal(got[:, :, 1], ob.observations[:n][kept][:, :, 0])
    assert not got[:, :, 0].any()
    # a Result that does not fit the agents' images (the surgery itself refuses a changed height)
    tall = DQN("CnnPolicy", Toy(spaces.Box(0, 255, (40, 36, 1), np.uint8), spaces.Discrete(2)), seed=1, **hp)
    with pytest.raises(ConversionError, match=r"^continue_from: observation 'obs' changed shape \[1, 36, 36\] -> "
                                              r"\[1, 40, 36\] beyond its unit axis 0; the replay buffer cannot be carried$"):
        cs.load_weights(tall, res, continue_from=old, replay_buffer=True)
    assert tall.replay_buffer.pos == 0


# ------------------------------------------------------------------ PPO's log_std


def ppo(actions, seed, **kw):
    return PPO("MlpPolicy", Toy(vec(3), vec(actions)), seed=seed, n_steps=32, batch_size=16, n_epochs=2,
               device="cpu", **kw)


def test_log_std_carried_by_action_unit():
    old = ppo(3, 0, policy_kwargs=dict(net_arch=[8]))
    old.learn(64)
    new = ppo(4, 1, policy_kwargs=dict(net_arch=[8], log_std_init=-0.5))
    res = surgery(old, new, dict(action_units=OLD_ACTS), dict(action_units=NEW_ACTS))
    done = cs.load_weights(new, res, continue_from=old, optimizer=True)
    assert done["log_std"] == {"carried": 2, "new": 2, "moments": True}
    lo, ln = old.policy.log_std.detach(), new.policy.log_std.detach()
    assert torch.all(lo != 0)                                           # trained, not its init
    assert torch.equal(ln[:2], lo[[2, 0]])                              # c, a
    assert torch.equal(ln[2:], torch.full((2,), -0.5))                 # d, e: the new agent's init
    so, sn = old.policy.optimizer.state[old.policy.log_std], new.policy.optimizer.state[new.policy.log_std]
    for k in ("exp_avg", "exp_avg_sq"):
        assert torch.equal(sn[k][:2], so[k][[2, 0]]) and not sn[k][2:].any() and so[k].any()
    # the graph's action mean is the surgery's: shared actions equal on shared observations
    x = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (8, 3)).astype(np.float32))
    with torch.no_grad():
        mo = old.policy.get_distribution(x).distribution.mean
        mn = new.policy.get_distribution(x).distribution.mean
    torch.testing.assert_close(mn[:, :2], mo[:, [2, 0]], atol=1e-5, rtol=1e-5)
    new.learn(32, reset_num_timesteps=False)
    assert new.num_timesteps == 32 and not torch.equal(new.policy.log_std.detach()[:2], lo[[2, 0]])
    # without the optimiser part: the values, not the moments
    plain = ppo(4, 2, policy_kwargs=dict(net_arch=[8], log_std_init=-0.5))
    done = cs.load_weights(plain, surgery(old, plain, dict(action_units=OLD_ACTS), dict(action_units=NEW_ACTS)),
                           continue_from=old)
    assert done["log_std"] == {"carried": 2, "new": 2} and len(plain.policy.optimizer.state) == 0
    assert torch.equal(plain.policy.log_std.detach()[:2], lo[[2, 0]])


def test_log_std_with_gsde():
    kw = dict(use_sde=True, policy_kwargs=dict(net_arch=[8], log_std_init=-1.0))
    old = ppo(3, 0, **kw)
    old.learn(64)
    lo = old.policy.log_std.detach()
    assert lo.shape == (8, 3) and torch.all(lo != -1.0)
    new = ppo(4, 1, use_sde=True, policy_kwargs=dict(net_arch=[8], log_std_init=-2.0))
    done = cs.load_weights(new, surgery(old, new, dict(action_units=OLD_ACTS), dict(action_units=NEW_ACTS)),
                           continue_from=old)
    ln = new.policy.log_std.detach()
    assert done["log_std"] == {"carried": 2, "new": 2}
    assert torch.equal(ln[:, :2], lo[:, [2, 0]]) and torch.equal(ln[:, 2:], torch.full((8, 2), -2.0))
    new.learn(32, reset_num_timesteps=False)
    # other gSDE features (the policy's last hidden layer): left at the new agent's init, and said so
    wide = ppo(4, 1, use_sde=True, policy_kwargs=dict(net_arch=[12], log_std_init=-2.0))
    done = cs.load_weights(wide, surgery(old, wide, dict(action_units=OLD_ACTS), dict(action_units=NEW_ACTS)),
                           continue_from=old)
    assert done["log_std"] == {"carried": 0, "new": 4,
                               "left": "the gSDE features changed (8 -> 12): the new agent's init kept"}
    assert torch.equal(wide.policy.log_std.detach(), torch.full((12, 4), -2.0))


def test_qrdqn_actions_mapped_through_the_quantile_ids():
    from sb3_contrib import QRDQN

    hp = dict(OFF, learning_starts=10_000, policy_kwargs=dict(net_arch=[8], n_quantiles=3))
    old = QRDQN("MlpPolicy", Toy(vec(2), spaces.Discrete(3)), seed=0, **hp)
    old.learn(60)
    new = QRDQN("MlpPolicy", Toy(vec(2), spaces.Discrete(2)), seed=1, **hp)
    res = surgery(old, new, dict(action_units=["l", "s", "r"]), dict(action_units=["r", "l"]))
    done = cs.load_weights(new, res, continue_from=old, replay_buffer=True)["replay_buffer"]
    a_old = old.replay_buffer.actions[:60, 0, 0].astype(int)
    kept = a_old != 1
    k = int(kept.sum())
    assert done["dropped_actions"] == 60 - k > 0 and new.replay_buffer.pos == k
    np.testing.assert_array_equal(new.replay_buffer.actions[:k, 0, 0].astype(int), np.where(a_old[kept] == 2, 0, 1))
    np.testing.assert_array_equal(new.replay_buffer.observations[:k], old.replay_buffer.observations[:60][kept])
    new.learn(10, reset_num_timesteps=False)


class Goal(Toy):
    """A goal-conditioned Toy for HerReplayBuffer: reward -|achieved - desired|."""

    def __init__(self):
        super().__init__(spaces.Dict({k: vec(2) for k in ("observation", "achieved_goal", "desired_goal")}),
                         spaces.Discrete(2))

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -np.abs(np.asarray(achieved_goal) - np.asarray(desired_goal)).sum(-1)


def test_buffers_that_cannot_be_carried_are_refused():
    from stable_baselines3 import HerReplayBuffer

    hp = dict(OFF, learning_starts=10_000, policy_kwargs=dict(net_arch=[8]))
    her = dict(replay_buffer_class=HerReplayBuffer, replay_buffer_kwargs=dict(n_sampled_goal=2))
    old = DQN("MultiInputPolicy", Goal(), seed=0, **hp, **her)
    old.learn(16)
    new = DQN("MultiInputPolicy", Goal(), seed=1, **hp, **her)
    with pytest.raises(ConversionError, match=r"^continue_from: a HerReplayBuffer cannot be carried "
                                              r"\(a ReplayBuffer or DictReplayBuffer can\)$"):
        cs.load_weights(new, surgery(old, new, {}, {}), continue_from=old, replay_buffer=True)
    assert new.replay_buffer.pos == 0
    small = dict(hp, optimize_memory_usage=True, replay_buffer_kwargs=dict(handle_timeout_termination=False))
    old = DQN("MlpPolicy", Toy(vec(2), spaces.Discrete(2)), seed=0, **small)
    old.learn(16)
    new = DQN("MlpPolicy", Toy(vec(3), spaces.Discrete(2)), seed=1, **small)
    with pytest.raises(ConversionError, match=r"^continue_from: replay buffers with optimize_memory_usage are "
                                              r"not supported$"):
        cs.load_weights(new, surgery(old, new, {}, {}), continue_from=old, replay_buffer=True)
    assert new.replay_buffer.pos == 0
    # by default (the recipe turns the buffer on) the same buffer is skipped, not refused: the weights
    # and the exploration rate still come over, and the result says what was left out and why
    done = cs.load_weights(new, surgery(old, new, {}, {}), continue_from=old)
    assert done["skipped"] == {"replay_buffer": "continue_from: replay buffers with optimize_memory_usage "
                                                "are not supported"}
    assert new.replay_buffer.pos == 0 and new.exploration_rate == pytest.approx(old.exploration_rate)
    assert "exploration" in done and "replay_buffer" not in done


def test_recipe_parts_that_do_not_act_are_skipped_on_policy():
    """PPO has no replay buffer and no exploration schedule: the recipe's parts are named as skipped."""
    old = ppo(3, 0, policy_kwargs=dict(net_arch=[8]))
    new = ppo(3, 1, policy_kwargs=dict(net_arch=[8]))
    done = cs.load_weights(new, surgery(old, new, dict(action_units=OLD_ACTS), dict(action_units=OLD_ACTS)),
                           continue_from=old)
    assert done["skipped"] == {"exploration": "PPO has no exploration schedule",
                               "replay_buffer": "the old PPO has no replay buffer"}
    for a, b in zip(old.policy.parameters(), new.policy.parameters()):
        assert torch.equal(a, b)   # same shapes, same ids: the surgery copies everything


def test_exploration_of_an_old_agent_that_never_stepped():
    """SB3 starts exploration_rate at 0.0: continuing from it would never explore. The recipe's
    default skips it (and says why); asked for explicitly, it is refused before anything is loaded."""
    hp = dict(OFF, learning_starts=10_000, policy_kwargs=dict(net_arch=[8]))
    old = DQN("MlpPolicy", Toy(vec(2), spaces.Discrete(2)), seed=0, **hp)
    new = DQN("MlpPolicy", Toy(vec(3), spaces.Discrete(2)), seed=1, **hp)
    res = surgery(old, new, {}, {})
    before = [p.detach().clone() for p in new.policy.parameters()]
    with pytest.raises(ConversionError, match=r"^continue_from: exploration: the old agent never stepped"):
        cs.load_weights(new, res, continue_from=old, exploration=True)
    assert all(torch.equal(a, b) for a, b in zip(before, new.policy.parameters()))
    done = cs.load_weights(new, res, continue_from=old)
    assert "exploration" not in done and "never stepped" in done["skipped"]["exploration"]
    assert new.exploration_schedule(1.0) == pytest.approx(new.exploration_initial_eps) and new.exploration_initial_eps > 0
