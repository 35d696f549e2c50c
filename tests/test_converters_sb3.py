"""converters.sb3: round trips of DQN, PPO, A2C and RecurrentPPO policies to annotated ONNX and back
(the surgeries of every algorithm and policy family are in test_sb3_surgery.py).

Slow (about a minute): each round trip builds an SB3 agent and exports it with the torch exporters
(RecurrentPPO under dynamo: half a minute)."""
from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from helpers import perturb  # noqa: E402

from sb3_contrib import RecurrentPPO  # noqa: E402
from stable_baselines3 import A2C, DQN, PPO, SAC  # noqa: E402

from onnx_surgery.converters import ConversionError  # noqa: E402
from onnx_surgery.converters import sb3 as cs  # noqa: E402

warnings.filterwarnings("ignore")
TOL = dict(rtol=1e-5, atol=1e-5)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class FirstTwo(gym.ObservationWrapper):
    """CartPole seen through 2 of its 4 observations (cart position, pole angle)."""

    def __init__(self, env):
        super().__init__(env)
        low, high = env.observation_space.low, env.observation_space.high
        self.observation_space = gym.spaces.Box(low[[0, 2]], high[[0, 2]], dtype=np.float32)

    def observation(self, obs):
        return obs[[0, 2]].astype(np.float32)


def dqn(seed=0, env=None):
    return DQN("MlpPolicy", env or gym.make("CartPole-v1"), policy_kwargs=dict(net_arch=[16]),
               learning_starts=0, buffer_size=200, batch_size=8, train_freq=1, seed=seed)


def ppo(seed=0, cls=PPO, env_id="CartPole-v1"):
    kw = dict(n_steps=16, batch_size=16) if cls is PPO else dict(n_steps=8)
    return cls("MlpPolicy", gym.make(env_id), policy_kwargs=dict(net_arch=[8]), seed=seed, **kw)


def rppo(seed=0, **policy_kwargs):
    return RecurrentPPO("MlpLstmPolicy", gym.make("CartPole-v1"), n_steps=16, batch_size=16, seed=seed,
                        policy_kwargs=dict(net_arch=[8], lstm_hidden_size=6, **policy_kwargs))


# --------------------------------------------------------------------------- helpers

def run(model, feeds):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    out = sess.run(None, {k: np.asarray(v) for k, v in feeds.items()})
    return dict(zip([o.name for o in model.graph.output], out))


def meta(model):
    return {p.key: p.value for p in model.metadata_props}


def layer_ids(model):
    return {p.value for n in model.graph.node for p in n.metadata_props if p.key == "onnx_surgery.layer_id"}




def observations(algo, n=5, seed=3):
    space = algo.observation_space
    space.seed(seed)
    return np.stack([space.sample() for _ in range(n)]).astype(np.float32)


def log_softmax(x):
    """torch's Categorical keeps normalised logits; the graph outputs the raw action_net ones."""
    x = np.asarray(x, np.float64)
    x = x - x.max(axis=-1, keepdims=True)
    return x - np.log(np.exp(x).sum(axis=-1, keepdims=True))


def q_values(algo, obs):
    with torch.no_grad():
        return algo.q_net(torch.as_tensor(obs)).numpy()


def actor_critic(algo, obs):
    policy = algo.policy
    with torch.no_grad():
        t = torch.as_tensor(obs)
        dist = policy.get_distribution(t).distribution
        head = dist.logits if hasattr(dist, "logits") else dist.mean
        return head.numpy(), policy.predict_values(t).numpy()


# --------------------------------------------------------------------------- DQN

@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_dqn_round_trip(dynamo, tmp_path):
    algo = dqn(0)
    path = tmp_path / "dqn.onnx"
    model = cs.export(algo, path, dynamo=dynamo)
    assert [i.name for i in model.graph.input] == ["obs"] and [o.name for o in model.graph.output] == ["q"]
    assert layer_ids(model) == {"q_net.hidden0", "q_net.out"}  # role names
    m = meta(model)
    assert json.loads(m["onnx_surgery.units.obs"]) == ["0", "1", "2", "3"]
    assert json.loads(m["onnx_surgery.units.q"]) == ["0", "1"]
    obs = observations(algo)
    np.testing.assert_allclose(run(model, {"obs": obs})["q"], q_values(algo, obs), **TOL)

    perturbed = perturb(onnx.load(path))
    fresh = dqn(7)
    old_opt = fresh.policy.optimizer
    cs.load_weights(fresh, perturbed)
    np.testing.assert_allclose(q_values(fresh, obs), run(perturbed, {"obs": obs})["q"], **TOL)
    for a, b in zip(fresh.q_net.state_dict().values(), fresh.q_net_target.state_dict().values()):
        assert torch.equal(a, b)  # target network synced
    opt = fresh.policy.optimizer
    assert opt is not old_opt and not opt.state
    assert {id(p) for g in opt.param_groups for p in g["params"]} == {id(p) for p in fresh.q_net.parameters()}
    assert opt.param_groups[0]["lr"] == old_opt.param_groups[0]["lr"]
    fresh.learn(total_timesteps=24)  # trains with the loaded weights and the new optimiser
    assert opt.state


def test_dqn_new_algo_with_more_observations(tmp_path):
    # the old agent saw 2 observations; the new one, built on the full env, sees 4.
    # The surgery result has the new model's graph, so it loads into the new algo.
    old = dqn(0, FirstTwo(gym.make("CartPole-v1")))
    old_model = cs.export(old, tmp_path / "old.onnx")
    assert json.loads(meta(old_model)["onnx_surgery.units.obs"]) == ["0", "1"]
    new = dqn(1)
    new_model = perturb(cs.export(new, tmp_path / "new.onnx"))
    with pytest.raises(ConversionError, match=r"q_net\.0\.weight"):
        cs.load_weights(new, old_model)  # the old file does not fit the new algo
    cs.load_weights(new, new_model)
    obs = observations(new)
    np.testing.assert_allclose(q_values(new, obs), run(new_model, {"obs": obs})["q"], **TOL)
    action, _ = new.predict(obs[0], deterministic=True)
    assert int(action) == int(np.argmax(run(new_model, {"obs": obs[:1]})["q"]))


# --------------------------------------------------------------------------- PPO / A2C

@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_ppo_round_trip(dynamo, tmp_path):
    algo = ppo(0)
    model = cs.export(algo, tmp_path / "ppo.onnx", dynamo=dynamo)
    assert [o.name for o in model.graph.output] == ["action_logits", "value"]
    assert layer_ids(model) == {"mlp_extractor.policy_net.hidden0", "mlp_extractor.value_net.hidden0",
                                "action_net", "value_net"}
    assert json.loads(meta(model)["onnx_surgery.units.action_logits"]) == ["0", "1"]
    obs = observations(algo)
    out = run(model, {"obs": obs})
    logits, values = actor_critic(algo, obs)
    np.testing.assert_allclose(log_softmax(out["action_logits"]), logits, **TOL)
    np.testing.assert_allclose(out["value"], values, **TOL)

    perturbed = perturb(model)
    fresh = ppo(5)
    old_opt = fresh.policy.optimizer
    cs.load_weights(fresh, perturbed)
    out = run(perturbed, {"obs": obs})
    logits, values = actor_critic(fresh, obs)
    np.testing.assert_allclose(logits, log_softmax(out["action_logits"]), **TOL)
    np.testing.assert_allclose(values, out["value"], **TOL)
    assert fresh.policy.optimizer is not old_opt
    assert fresh.policy.optimizer.defaults["eps"] == old_opt.defaults["eps"] == 1e-5
    fresh.learn(total_timesteps=16)


def test_a2c_and_box_actions():
    algo = ppo(0, cls=A2C)
    model = cs.export(algo, dynamo=False)
    obs = observations(algo)
    logits, values = actor_critic(algo, obs)
    np.testing.assert_allclose(log_softmax(run(model, {"obs": obs})["action_logits"]), logits, **TOL)
    cs.load_weights(ppo(3, cls=A2C), model)

    box = ppo(0, env_id="Pendulum-v1")
    model = cs.export(box, dynamo=False)
    assert [o.name for o in model.graph.output] == ["action_mean", "value"]
    assert json.loads(meta(model)["onnx_surgery.units.action_mean"]) == ["0"]
    obs = observations(box)
    mean, values = actor_critic(box, obs)
    out = run(model, {"obs": obs})
    np.testing.assert_allclose(out["action_mean"], mean, **TOL)
    np.testing.assert_allclose(out["value"], values, **TOL)


# --------------------------------------------------------------------------- RecurrentPPO

def recurrent_reference(algo, obs, states, episode_start):
    policy = algo.policy
    t = lambda a: torch.as_tensor(np.asarray(a))  # noqa: E731
    with torch.no_grad():
        dist, pi_states = policy.get_distribution(t(obs), (t(states["h_pi"]), t(states["c_pi"])),
                                                  t(episode_start))
        values = policy.predict_values(t(obs), (t(states["h_vf"]), t(states["c_vf"])), t(episode_start))
        _, vf_states = policy._process_sequence(
            policy.extract_features(t(obs), policy.vf_features_extractor),
            (t(states["h_vf"]), t(states["c_vf"])), t(episode_start), policy.lstm_critic)
    return {"action_logits": dist.distribution.logits.numpy(), "value": values.numpy(),
            "h_pi_out": pi_states[0].numpy(), "c_pi_out": pi_states[1].numpy(),
            "h_vf_out": vf_states[0].numpy(), "c_vf_out": vf_states[1].numpy()}


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_recurrent_ppo_round_trip(dynamo, tmp_path):
    algo = rppo(0)
    model = cs.export(algo, tmp_path / "rppo.onnx", dynamo=dynamo)
    assert [i.name for i in model.graph.input] == ["obs", "h_pi", "c_pi", "h_vf", "c_vf", "episode_start"]
    assert [o.name for o in model.graph.output] == ["action_logits", "value", "h_pi_out", "c_pi_out",
                                                    "h_vf_out", "c_vf_out"]
    assert layer_ids(model) == {"lstm_actor", "lstm_critic", "mlp_extractor.policy_net.hidden0",
                                "mlp_extractor.value_net.hidden0", "action_net", "value_net"}
    assert {n.op_type for n in model.graph.node} >= {"LSTM", "Gemm"}
    rng = np.random.default_rng(0)
    obs = observations(algo, n=4)
    states = {k: rng.standard_normal((1, 4, 6)).astype(np.float32) for k in ("h_pi", "c_pi", "h_vf", "c_vf")}
    episode_start = np.array([0.0, 1.0, 0.0, 1.0], np.float32)  # two environments reset their states
    feeds = {"obs": obs, **states, "episode_start": episode_start}
    out = run(model, feeds)
    out["action_logits"] = log_softmax(out["action_logits"])
    for name, ref in recurrent_reference(algo, obs, states, episode_start).items():
        np.testing.assert_allclose(out[name], ref, err_msg=name, **TOL)

    perturbed = perturb(model)
    fresh = rppo(9)
    cs.load_weights(fresh, perturbed)
    out = run(perturbed, feeds)
    out["action_logits"] = log_softmax(out["action_logits"])
    for name, ref in recurrent_reference(fresh, obs, states, episode_start).items():
        np.testing.assert_allclose(ref, out[name], err_msg=name, **TOL)
    fresh.learn(total_timesteps=16)


def test_recurrent_ppo_without_critic_lstm():
    algo = rppo(0, enable_critic_lstm=False)
    model = cs.export(algo, dynamo=False)
    assert [i.name for i in model.graph.input] == ["obs", "h_pi", "c_pi", "episode_start"]
    assert "critic" in layer_ids(model)
    cs.load_weights(rppo(1, enable_critic_lstm=False), perturb(model))


# --------------------------------------------------------------------------- bad input

class NotAnAlgorithm:
    """Not an SB3 algorithm at all."""
    policy = None


def test_unsupported_and_mismatched():
    her = NotAnAlgorithm()
    with pytest.raises(ConversionError, match=r"unsupported algorithm NotAnAlgorithm; supported: A2C, PPO, DQN, SAC.*converters\.torch"):
        cs.export(her)
    with pytest.raises(ConversionError, match="unsupported algorithm"):
        cs.load_weights(her, "whatever.onnx")
    sde = SAC("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10, use_sde=True)
    with pytest.raises(ConversionError, match="use_sde=True is not supported"):
        cs.export(sde)

    model = cs.export(dqn(0), dynamo=False)
    wider = DQN("MlpPolicy", gym.make("CartPole-v1"), policy_kwargs=dict(net_arch=[17]), buffer_size=10)
    before = {k: v.clone() for k, v in wider.policy.state_dict().items()}
    opt = wider.policy.optimizer
    with pytest.raises(ConversionError, match=r"q_net\.0\.weight"):
        cs.load_weights(wider, model)
    after = wider.policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert wider.policy.optimizer is opt
    with pytest.raises(ConversionError):  # a PPO file into a DQN
        cs.load_weights(dqn(0), cs.export(ppo(0), dynamo=False))
