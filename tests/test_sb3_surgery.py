"""converters.sb3 through a whole surgery, for every algorithm and policy family.

Each case: an old agent on the old spaces and a new agent on the new ones (one more observation
feature, image channel or Dict key; where the actions are a Box, one more action dimension),
both exported, the surgery and its verification, our own onnxruntime comparison of old and new
outputs on shared inputs, load_weights into the new agent, whose own forward pass (predict with
deterministic=True, the Q-values or critic values) must match the old agent's, and a few
training steps after loading.

Slow (about 35 s of CPU): two agents built, exported and trained a few steps for each of 51 cases."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import pytest
import torch
from gymnasium import spaces


from sb3_contrib import QRDQN, TQC, MaskablePPO, RecurrentPPO  # noqa: E402
from stable_baselines3 import A2C, DDPG, DQN, PPO, SAC, TD3  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecNormalize  # noqa: E402

import onnx_surgery  # noqa: E402
from onnx_surgery.converters import ConversionError  # noqa: E402
from onnx_surgery.converters import sb3 as cs  # noqa: E402
from toy_env import Toy  # noqa: E402

warnings.filterwarnings("ignore")
TOL = dict(rtol=1e-5, atol=1e-5)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --------------------------------------------------------------------------- environments

def vec(n):
    return spaces.Box(-1.0, 1.0, (n,), np.float32)


def image(channels):  # 36x36 is the smallest image NatureCNN takes (8/4, 4/2, 3/1 kernels)
    return spaces.Box(0, 255, (36, 36, channels), np.uint8)


OBS = {"MlpPolicy": (vec(3), vec(4)),
       "CnnPolicy": (image(3), image(4)),
       # a key that grows (pos 2 -> 3) and a new key (extra)
       "MultiInputPolicy": (spaces.Dict({"goal": vec(2), "pos": vec(2)}),
                            spaces.Dict({"extra": vec(1), "goal": vec(2), "pos": vec(3)}))}

ALGOS = {
    "A2C": (A2C, dict(n_steps=4)),
    "PPO": (PPO, dict(n_steps=16, batch_size=8, n_epochs=1)),
    "MaskablePPO": (MaskablePPO, dict(n_steps=16, batch_size=8, n_epochs=1)),
    "RecurrentPPO": (RecurrentPPO, dict(n_steps=16, batch_size=8, n_epochs=1)),
    "DQN": (DQN, dict(learning_starts=0, buffer_size=64, batch_size=4, train_freq=4)),
    "QRDQN": (QRDQN, dict(learning_starts=0, buffer_size=64, batch_size=4, train_freq=4)),
    "SAC": (SAC, dict(learning_starts=0, buffer_size=64, batch_size=4, train_freq=4)),
    "TQC": (TQC, dict(learning_starts=0, buffer_size=64, batch_size=4, train_freq=4)),
    "TD3": (TD3, dict(learning_starts=0, buffer_size=64, batch_size=4, train_freq=4)),
    "DDPG": (DDPG, dict(learning_starts=0, buffer_size=64, batch_size=4, train_freq=4)),
}
DISCRETE = {"A2C", "PPO", "MaskablePPO", "RecurrentPPO", "DQN", "QRDQN"}
OFF_POLICY_AC = {"SAC", "TQC", "TD3", "DDPG"}


def build(name, policy, obs_space, act_space, seed, **policy_kwargs):
    cls, kw = ALGOS[name]
    pk = dict(net_arch=[8], **policy_kwargs)
    if name in ("QRDQN", "TQC"):
        pk["n_quantiles"] = 5
    if name == "RecurrentPPO":
        pk["lstm_hidden_size"] = 6
        policy = policy.replace("Policy", "LstmPolicy")
    if policy.startswith("Cnn"):
        pk["features_extractor_kwargs"] = {"features_dim": 16}
    return cls(policy, Toy(obs_space, act_space), policy_kwargs=pk, seed=seed, **kw)


# --------------------------------------------------------------------------- our own comparison

def run(model, feeds):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    names = {i.name for i in sess.get_inputs()}
    out = sess.run(None, {k: np.asarray(v) for k, v in feeds.items() if k in names})
    return dict(zip([o.name for o in sess.get_outputs()], out))


def sample(space, n, rng):
    """n observations of an SB3 (channel-first) space, images with every value 0..255."""
    if isinstance(space, spaces.Dict):
        return {k: sample(s, n, rng) for k, s in space.spaces.items()}
    if space.dtype == np.uint8:
        return rng.integers(0, 256, size=(n, *space.shape)).astype(np.uint8)
    return rng.uniform(-1, 1, size=(n, *space.shape)).astype(np.float32)


def widen(old, new_space):
    """The old observations in the new space: shared units (the leading ones along the feature
    or channel axis 1, by position) copied, new units and new keys zero."""
    if isinstance(new_space, spaces.Dict):
        n = len(next(iter(old.values())))
        return {k: widen(old[k], s) if k in old else np.zeros((n, *s.shape), s.dtype)
                for k, s in new_space.spaces.items()}
    out = np.zeros((old.shape[0], *new_space.shape), new_space.dtype)
    out[:, :old.shape[1]] = old
    return out


def feeds(obs):
    return {f"obs.{k}": v for k, v in obs.items()} if isinstance(obs, dict) else {"obs": obs}


def actions_pair(n_old, n_new, n, rng):
    old = rng.uniform(-1, 1, size=(n, n_old)).astype(np.float32)
    new = np.zeros((n, n_new), np.float32)
    new[:, :n_old] = old
    return old, new


def compare_graphs(old_model, new_model, old_obs, new_obs, old_act, new_act, kind):
    """Old graph on old inputs against the new graph on the same values (new units zero):
    outputs on shared units within 1e-5."""
    extra_old = {"actions": old_act} if old_act is not None else {}
    extra_new = {"actions": new_act} if new_act is not None else {}
    a = run(old_model, {**feeds(old_obs), **extra_old, **_states(old_model, old_obs)})
    b = run(new_model, {**feeds(new_obs), **extra_new, **_states(new_model, new_obs)})
    assert set(a) == set(b)
    for name, ref in a.items():
        got = b[name]
        if name.startswith("action") and ref.shape[-1] != got.shape[-1]:
            got = got[..., :ref.shape[-1]]  # the new action dimension is a new unit
        np.testing.assert_allclose(got, ref, err_msg=name, **TOL)


def _states(model, obs):
    n = len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)
    rng = np.random.default_rng(5)
    out = {}
    for vi in model.graph.input:
        if vi.name in ("h_pi", "c_pi", "h_vf", "c_vf"):
            dims = [d.dim_value for d in vi.type.tensor_type.shape.dim]
            out[vi.name] = rng.standard_normal((dims[0], n, dims[2])).astype(np.float32)
        elif vi.name == "episode_start":
            out[vi.name] = np.array([0.0, 1.0] * (n // 2) + [0.0] * (n % 2), np.float32)
    return out


# --------------------------------------------------------------------------- the agents' own forward pass

def agent_outputs(algo, obs, actions):
    """What the agent itself computes: predict(deterministic=True) and its Q-values / values."""
    policy = algo.policy
    if isinstance(algo, RecurrentPPO):
        n = len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)
        start = np.ones(n, dtype=bool)
        act, _ = algo.predict(obs, episode_start=start, deterministic=True)
        t, _ = policy.obs_to_tensor(obs)
        zeros = torch.zeros(policy.lstm_hidden_state_shape[0], n, policy.lstm_hidden_state_shape[2])
        with torch.no_grad():
            values = policy.predict_values(t, (zeros, zeros), torch.ones(n))
        return {"action": act, "value": values.numpy()}
    act, _ = algo.predict(obs, deterministic=True)
    out = {"action": np.asarray(act)}
    t, _ = policy.obs_to_tensor(obs)
    with torch.no_grad():
        if isinstance(algo, QRDQN):
            out["quantiles"] = policy.quantile_net(t).numpy()
        elif isinstance(algo, DQN):
            out["q"] = policy.q_net(t).numpy()
        elif isinstance(algo, (SAC, TQC, TD3)):
            q = policy.critic(t, torch.as_tensor(actions))
            out["critic"] = (torch.stack(q, 1) if isinstance(q, tuple) else q).numpy()
        else:
            out["value"] = policy.predict_values(t).numpy()
    return out


def compare_agents(old, new, old_obs, new_obs, old_act, new_act):
    a = agent_outputs(old, old_obs, old_act)
    b = agent_outputs(new, new_obs, new_act)
    for name, ref in a.items():
        got = b[name]
        if name == "action" and got.ndim == 2 and got.shape[1] != ref.shape[1]:
            got = got[:, :ref.shape[1]]
        if name == "action" and ref.dtype.kind in "iu":
            np.testing.assert_array_equal(got, ref, err_msg=name)
        else:
            np.testing.assert_allclose(got, ref, err_msg=name, **TOL)


def targets_synced(algo):
    policy = algo.policy
    pairs = [("q_net", "q_net_target"), ("quantile_net", "quantile_net_target"),
             ("critic", "critic_target"), ("actor", "actor_target")]
    for online, target in pairs:
        if hasattr(policy, target):
            a, b = getattr(policy, online).state_dict(), getattr(policy, target).state_dict()
            assert all(torch.equal(a[k], b[k]) for k in a), target


# --------------------------------------------------------------------------- the matrix

CASES = [(name, policy) for policy in OBS for name in ALGOS]
# the dynamo exporter on the images (Cast, /255) and on the Dict inputs through the off-policy actor and
# critics; test_converters_sb3.py runs it on DQN, PPO and RecurrentPPO (the legacy one is 10x faster)
DYNAMO = {("DQN", "CnnPolicy"), ("SAC", "MultiInputPolicy")}


@pytest.mark.parametrize("name,policy", CASES, ids=[f"{n}-{p}" for n, p in CASES])
def test_surgery_preserves_and_the_agent_trains_on(name, policy):
    discrete = name in DISCRETE
    act_old, act_new = (spaces.Discrete(2), spaces.Discrete(2)) if discrete else (vec(1), vec(2))
    obs_old, obs_new = OBS[policy]
    old = build(name, policy, obs_old, act_old, seed=0)
    new = build(name, policy, obs_new, act_new, seed=1)
    dynamo = (name, policy) in DYNAMO
    old_model = cs.export(old, dynamo=dynamo)
    new_model = cs.export(new, dynamo=dynamo)

    result = onnx_surgery.surgery(old_model, new_model)
    assert result.plan.expected_preserved, result.plan.to_dict()["notes"]
    assert result.verification.preserved, result.verification.as_dict()

    rng = np.random.default_rng(2)
    o_old = sample(old.observation_space, 6, rng)
    o_new = widen(o_old, new.observation_space)
    a_old, a_new = (None, None) if name not in OFF_POLICY_AC else actions_pair(1, 2, 6, rng)
    compare_graphs(old_model, result.model, o_old, o_new, a_old, a_new, name)

    cs.load_weights(new, result.model)
    compare_agents(old, new, o_old, o_new, a_old, a_new)
    targets_synced(new)
    new.learn(total_timesteps=16)


@pytest.mark.parametrize("name", ["PPO", "A2C", "RecurrentPPO"])
def test_box_actions_for_on_policy_algorithms(name):
    """A Box action space: one more action dimension (log_std stays the new agent's own)."""
    old = build(name, "MlpPolicy", vec(3), vec(1), seed=0)
    new = build(name, "MlpPolicy", vec(4), vec(2), seed=1)
    result = onnx_surgery.surgery(cs.export(old, dynamo=False), cs.export(new, dynamo=False))
    assert result.verification.preserved
    assert [o.name for o in result.model.graph.output][:2] == ["action_mean", "value"]
    o_old = sample(old.observation_space, 6, np.random.default_rng(0))
    o_new = widen(o_old, new.observation_space)
    compare_graphs(cs.export(old, dynamo=False), result.model, o_old, o_new, None, None, name)
    cs.load_weights(new, result.model)
    compare_agents(old, new, o_old, o_new, None, None)
    new.learn(total_timesteps=16)


@pytest.mark.parametrize("share", [True, False], ids=["shared", "separate"])
@pytest.mark.parametrize("name", ["PPO", "SAC"])
def test_shared_and_separate_feature_extractors(name, share):
    discrete = name in DISCRETE
    act_old, act_new = (spaces.Discrete(2),) * 2 if discrete else (vec(1), vec(2))
    old = build(name, "CnnPolicy", image(3), act_old, seed=0, share_features_extractor=share)
    new = build(name, "CnnPolicy", image(4), act_new, seed=1, share_features_extractor=share)
    old_model = cs.export(old, dynamo=False)
    ids = {p.value for n in old_model.graph.node for p in n.metadata_props if p.key == "onnx_surgery.layer_id"}
    prefixes = ({"features_extractor"} if share else {"pi_features_extractor", "vf_features_extractor"}) \
        if name == "PPO" else ({"actor.features_extractor"} if share else
                               {"actor.features_extractor", "critic.features_extractor"})
    assert {f"{p}.cnn.conv{k}" for p in prefixes for k in range(3)} <= ids
    result = onnx_surgery.surgery(old_model, cs.export(new, dynamo=False))
    assert result.verification.preserved
    rng = np.random.default_rng(1)
    o_old = sample(old.observation_space, 4, rng)
    o_new = widen(o_old, new.observation_space)
    a_old, a_new = (None, None) if discrete else actions_pair(1, 2, 4, rng)
    compare_graphs(old_model, result.model, o_old, o_new, a_old, a_new, name)
    cs.load_weights(new, result.model)
    compare_agents(old, new, o_old, o_new, a_old, a_new)
    new.learn(total_timesteps=16)


# --------------------------------------------------------------------------- images: frames and the channel axis

def frame_stack(n_stack, seed):
    env = VecFrameStack(DummyVecEnv([lambda: Toy(image(1), spaces.Discrete(2))]), n_stack=n_stack)
    return PPO("CnnPolicy", env, n_steps=16, batch_size=8, n_epochs=1, seed=seed,
               policy_kwargs=dict(net_arch=[8], features_extractor_kwargs={"features_dim": 16}))


def test_one_more_stacked_frame_keeps_the_newest_frames_aligned():
    # VecFrameStack puts the newest frame last; naming the frames by their age pairs the old
    # newest frame with the new newest one (positional ids would pair the oldest ones)
    old, new = frame_stack(3, 0), frame_stack(4, 1)
    old_model = cs.export(old, dynamo=False, obs_units=["t-2", "t-1", "t"])
    new_model = cs.export(new, dynamo=False, obs_units=["t-3", "t-2", "t-1", "t"])
    result = onnx_surgery.surgery(old_model, new_model)
    assert result.verification.preserved
    o_old = sample(old.observation_space, 4, np.random.default_rng(0))
    o_new = np.concatenate([np.zeros_like(o_old[:, :1]), o_old], axis=1)  # the oldest frame is the new one
    a = run(old_model, {"obs": o_old})
    b = run(result.model, {"obs": o_new})
    for k in a:
        np.testing.assert_allclose(b[k], a[k], **TOL)
    cs.load_weights(new, result.model)
    np.testing.assert_array_equal(new.predict(o_new, deterministic=True)[0], old.predict(o_old, deterministic=True)[0])
    new.learn(total_timesteps=16)


def test_channel_axis_is_inferred_behind_the_preprocessing():
    """Without the axis the converter declares, the tool finds the channel axis behind Cast and /255
    (the error was: input 'obs' has 84 units along axis 3, but its unit list has 3 ids)."""
    old = build("DQN", "CnnPolicy", image(3), spaces.Discrete(2), seed=0)
    new = build("DQN", "CnnPolicy", image(4), spaces.Discrete(2), seed=1)
    models = []
    for algo, units in ((old, ["r", "g", "b"]), (new, ["r", "g", "b", "depth"])):
        m = cs.export(algo, dynamo=False, obs_units=units)
        assert dict((p.key, p.value) for p in m.metadata_props)["onnx_surgery.axis.obs"] == "1"
        keep = [p for p in m.metadata_props if p.key != "onnx_surgery.axis.obs"]
        del m.metadata_props[:]
        m.metadata_props.extend(keep)
        assert {"Div", "Cast"} <= {n.op_type for n in m.graph.node}
        models.append(m)
    assert onnx_surgery.inspect(models[0])["inputs"][0]["axis"] == 1
    result = onnx_surgery.surgery(*models)
    assert result.verification.preserved
    o_old = sample(old.observation_space, 4, np.random.default_rng(0))
    np.testing.assert_allclose(run(result.model, {"obs": widen(o_old, new.observation_space)})["q"],
                               run(models[0], {"obs": o_old})["q"], **TOL)


# --------------------------------------------------------------------------- Dict observations

def test_a_removed_dict_key_is_reported():
    old = build("PPO", "MultiInputPolicy", spaces.Dict({"goal": vec(2), "pos": vec(2), "sonar": vec(3)}),
                spaces.Discrete(2), seed=0)
    new = build("PPO", "MultiInputPolicy", spaces.Dict({"goal": vec(2), "pos": vec(2)}), spaces.Discrete(2), seed=1)
    result = onnx_surgery.surgery(cs.export(old, dynamo=False), cs.export(new, dynamo=False))
    report = result.report()
    ports = {(p["kind"], p["name"]): p["status"] for p in report["ports"]}
    assert ports[("input", "obs.sonar")] == "removed"
    assert any("obs.sonar" in r for r in report["not_preserved_because"])
    assert not result.plan.expected_preserved
    cs.load_weights(new, result.model)  # the rest still transfers
    o = sample(new.observation_space, 3, np.random.default_rng(0))
    o_old = dict(o, sonar=np.zeros((3, 3), np.float32))  # with the removed key silent, the function is the old one
    compare_agents(old, new, o_old, o, None, None)


# --------------------------------------------------------------------------- role names

@pytest.mark.parametrize("name", ["DQN", "QRDQN", "TD3"])
def test_an_inserted_hidden_layer_pairs_by_role(name):
    """net_arch [8] -> [8, 8]: the output layer keeps its id (q_net.out, not q_net.2 -> q_net.4)."""
    act = spaces.Discrete(2) if name in DISCRETE else vec(1)
    old = build(name, "MlpPolicy", vec(3), act, seed=0)
    new = ALGOS[name][0]("MlpPolicy", Toy(vec(3), act), seed=1, **ALGOS[name][1],
                         policy_kwargs=dict(net_arch=[8, 8], **({"n_quantiles": 5} if name == "QRDQN" else {})))
    old_model, new_model = cs.export(old, dynamo=False), cs.export(new, dynamo=False)
    stack = {"DQN": "q_net", "QRDQN": "quantile_net", "TD3": "actor.mu"}[name]
    layers = {lp["id"]: lp["status"] for lp in onnx_surgery.plan(old_model, new_model).to_dict()["layers"]}
    assert layers[f"{stack}.out"] == "transferred" and layers[f"{stack}.hidden0"] == "transferred"
    assert layers[f"{stack}.hidden1"] == "new"
    result = onnx_surgery.surgery(old_model, new_model)
    assert result.verification.preserved
    cs.load_weights(new, result.model)
    rng = np.random.default_rng(0)
    o = sample(old.observation_space, 5, rng)
    a = None if name in DISCRETE else rng.uniform(-1, 1, (5, 1)).astype(np.float32)
    compare_agents(old, new, o, o, a, a)


# --------------------------------------------------------------------------- VecNormalize

class NoVelocity(gym.ObservationWrapper):
    """Pendulum without its angular velocity: [cos, sin]."""

    def __init__(self, env):
        super().__init__(env)
        box = env.observation_space
        self.observation_space = spaces.Box(box.low[:2], box.high[:2], dtype=np.float32)

    def observation(self, obs):
        return obs[:2].astype(np.float32)


def test_sac_with_vecnormalize(tmp_path):
    """The README example: SAC on Pendulum, 2 -> 3 observations, VecNormalize carried along."""
    old_env = VecNormalize(DummyVecEnv([lambda: NoVelocity(gym.make("Pendulum-v1"))]), norm_reward=False)
    old = SAC("MlpPolicy", old_env, policy_kwargs=dict(net_arch=[16]), learning_starts=0, buffer_size=200,
              batch_size=8, train_freq=8, seed=0)
    old.learn(total_timesteps=64)  # statistics that are not the identity
    old_env.save(tmp_path / "vecnormalize.pkl")
    cs.export(old, tmp_path / "old.onnx", obs_units=["cos", "sin"])

    new_env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    new = SAC("MlpPolicy", new_env, policy_kwargs=dict(net_arch=[16]), learning_starts=0, buffer_size=200,
              batch_size=8, train_freq=8, seed=1)
    cs.export(new, tmp_path / "new.onnx", obs_units=["cos", "sin", "theta_dot"])
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    assert result.verification.preserved
    result.save(tmp_path / "result.onnx")
    cs.load_weights(new, tmp_path / "result.onnx")
    saved = (tmp_path / "vecnormalize.pkl").read_bytes()
    new_norm = cs.remap_vecnormalize(tmp_path / "vecnormalize.pkl", result, new_env)
    assert (tmp_path / "vecnormalize.pkl").read_bytes() == saved  # the saved file is not touched
    new.set_env(new_norm)

    src = old_env.obs_rms
    np.testing.assert_array_equal(new_norm.obs_rms.mean, [*src.mean, 0.0])
    np.testing.assert_array_equal(new_norm.obs_rms.var, [*src.var, 1.0])
    assert new_norm.obs_rms.count == src.count and new_norm.clip_obs == old_env.clip_obs
    raw_old = np.random.default_rng(0).uniform(-1, 1, (6, 2)).astype(np.float32)
    raw_new = np.concatenate([raw_old, np.zeros((6, 1), np.float32)], axis=1)
    n_old, n_new = old_env.normalize_obs(raw_old), new_norm.normalize_obs(raw_new)
    np.testing.assert_allclose(n_new[:, :2], n_old, **TOL)
    assert np.all(n_new[:, 2] == 0.0)  # a zero input stays zero (mean 0, var 1, epsilon, clip_obs)
    # the whole agent, normaliser included, acts as the old one
    np.testing.assert_allclose(new.predict(n_new, deterministic=True)[0], old.predict(n_old, deterministic=True)[0],
                               **TOL)
    with torch.no_grad():
        q_old = old.critic(torch.as_tensor(n_old), torch.zeros(6, 1))
        q_new = new.critic(torch.as_tensor(n_new), torch.zeros(6, 1))
    for a, b in zip(q_old, q_new):
        np.testing.assert_allclose(b.numpy(), a.numpy(), **TOL)
    new.learn(total_timesteps=16)
    assert new_norm.obs_rms.count > src.count  # and the statistics keep updating


def test_vecnormalize_dict_keys():
    old_space = spaces.Dict({"goal": vec(2), "pos": vec(2), "sonar": vec(1)})
    new_space = spaces.Dict({"extra": vec(1), "goal": vec(2), "pos": vec(3)})
    old_env = VecNormalize(DummyVecEnv([lambda: Toy(old_space, spaces.Discrete(2))]))
    old = PPO("MultiInputPolicy", old_env, n_steps=16, batch_size=8, n_epochs=1, policy_kwargs=dict(net_arch=[8]), seed=0)
    old.learn(total_timesteps=16)
    new_env = DummyVecEnv([lambda: Toy(new_space, spaces.Discrete(2))])
    new = PPO("MultiInputPolicy", new_env, n_steps=16, batch_size=8, n_epochs=1, policy_kwargs=dict(net_arch=[8]), seed=1)
    result = onnx_surgery.surgery(cs.export(old, dynamo=False), cs.export(new, dynamo=False))
    before = {k: (v.mean.copy(), v.var.copy()) for k, v in old_env.obs_rms.items()}
    norm = cs.remap_vecnormalize(old_env, result, new_env)
    assert set(norm.obs_rms) == {"extra", "goal", "pos"}  # sonar dropped, extra added
    np.testing.assert_array_equal(norm.obs_rms["extra"].mean, [0.0])
    np.testing.assert_array_equal(norm.obs_rms["extra"].var, [1.0])
    np.testing.assert_array_equal(norm.obs_rms["goal"].mean, old_env.obs_rms["goal"].mean)
    np.testing.assert_array_equal(norm.obs_rms["pos"].mean[:2], old_env.obs_rms["pos"].mean)
    np.testing.assert_array_equal(norm.obs_rms["pos"].var, [*old_env.obs_rms["pos"].var, 1.0])
    for k, (m, v) in before.items():  # the old normaliser is not modified
        np.testing.assert_array_equal(old_env.obs_rms[k].mean, m)
        np.testing.assert_array_equal(old_env.obs_rms[k].var, v)
    zero = {k: np.zeros((1, *s.shape), np.float32) for k, s in new_space.spaces.items()}
    zero["pos"][0, :2] = 0.5
    out = norm.normalize_obs(zero)
    assert out["extra"][0, 0] == 0.0 and out["pos"][0, 2] == 0.0


# --------------------------------------------------------------------------- bad input

def test_unsupported_inputs_are_one_line_errors():
    class Custom(torch.nn.Module):
        pass
    disc = A2C("MlpPolicy", Toy(spaces.Discrete(5), spaces.Discrete(2)), n_steps=4)
    with pytest.raises(ConversionError, match=r"observation space is Discrete, only Box.*converters\.torch") as e:
        cs.export(disc)
    assert "\n" not in str(e.value)
    with pytest.raises(ConversionError, match="unsupported algorithm Custom; supported: A2C, PPO, DQN, SAC, TD3, DDPG"):
        cs.export(Custom())
    ppo = build("PPO", "MultiInputPolicy", OBS["MultiInputPolicy"][0], spaces.Discrete(2), seed=0)
    with pytest.raises(ConversionError, match=r"obs_units names \['nope'\]"):
        cs.export(ppo, obs_units={"nope": ["a"]})
    with pytest.raises(ConversionError, match=r"3 unit ids given for 'obs', which has 4 channels"):
        cs.export(build("DQN", "CnnPolicy", image(4), spaces.Discrete(2), seed=0), obs_units=["a", "b", "c"])
    with pytest.raises(ConversionError, match="expected the Result"):
        cs.remap_vecnormalize(VecNormalize(DummyVecEnv([lambda: Toy(vec(2), spaces.Discrete(2))])), "x",
                              DummyVecEnv([lambda: Toy(vec(2), spaces.Discrete(2))]))


def test_untraceable_features_extractor():
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class DataDependent(BaseFeaturesExtractor):
        def __init__(self, space):
            super().__init__(space, features_dim=4)
            self.fc = torch.nn.Linear(space.shape[0], 4)

        def forward(self, obs):
            if obs.sum() > 0:  # control flow on values: the exporters cannot keep both branches
                return self.fc(obs)
            return -self.fc(obs)

    algo = PPO("MlpPolicy", Toy(vec(3), spaces.Discrete(2)), n_steps=16, batch_size=8,
               policy_kwargs=dict(net_arch=[8], features_extractor_class=DataDependent))
    with pytest.raises(ConversionError, match=r"PPO with ActorCriticPolicy: .*converters\.torch") as e:
        cs.export(algo, dynamo=True)
    assert "\n" not in str(e.value) and "\x1b" not in str(e.value)
    # the legacy exporter traces one branch: caught by running the graph on other observations
    with pytest.raises(ConversionError, match=r"differs from the policy on other observations.*converters\.torch") as e:
        cs.export(algo, dynamo=False)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("name", ["DQN", "QRDQN", "PPO"])
def test_one_more_discrete_action(name):
    """Discrete(2) -> Discrete(3): the old actions keep their Q-values (QR-DQN: every quantile of them,
    although the new action's quantiles sit between the old ones in the flat output)."""
    old = build(name, "MlpPolicy", vec(3), spaces.Discrete(2), seed=0)
    new = build(name, "MlpPolicy", vec(3), spaces.Discrete(3), seed=1)
    old_model, new_model = cs.export(old, dynamo=False), cs.export(new, dynamo=False)
    result = onnx_surgery.surgery(old_model, new_model)
    assert result.verification.preserved
    o = sample(old.observation_space, 6, np.random.default_rng(0))
    a, b = run(old_model, {"obs": o}), run(result.model, {"obs": o})
    cs.load_weights(new, result.model)
    t = torch.as_tensor(o)
    with torch.no_grad():
        if name == "QRDQN":
            np.testing.assert_allclose(b["quantiles"].reshape(6, 5, 3)[:, :, :2], a["quantiles"].reshape(6, 5, 2), **TOL)
            np.testing.assert_allclose(new.policy.quantile_net(t)[:, :, :2].numpy(),
                                       old.policy.quantile_net(t).numpy(), **TOL)
        elif name == "DQN":
            np.testing.assert_allclose(b["q"][:, :2], a["q"], **TOL)
            np.testing.assert_allclose(new.q_net(t)[:, :2].numpy(), old.q_net(t).numpy(), **TOL)
        else:
            np.testing.assert_allclose(b["action_logits"][:, :2], a["action_logits"], **TOL)
            np.testing.assert_allclose(b["value"], a["value"], **TOL)
            np.testing.assert_allclose(new.policy.predict_values(t).numpy(), old.policy.predict_values(t).numpy(), **TOL)
    new.learn(total_timesteps=16)


def test_dict_with_an_image_key():
    """A Dict with an image (NatureCNN inside the CombinedExtractor) that gains a channel, and a new key."""
    old_space = spaces.Dict({"camera": image(3), "pos": vec(2)})
    new_space = spaces.Dict({"camera": image(4), "pos": vec(2), "wind": vec(1)})
    old = build("PPO", "MultiInputPolicy", old_space, spaces.Discrete(2), seed=0)
    new = build("PPO", "MultiInputPolicy", new_space, spaces.Discrete(2), seed=1)
    old_model, new_model = cs.export(old, dynamo=False), cs.export(new, dynamo=False)
    meta = {p.key: p.value for p in new_model.metadata_props}
    assert meta["onnx_surgery.axis.obs.camera"] == "1" and meta["onnx_surgery.axis.obs.pos"] == "1"
    result = onnx_surgery.surgery(old_model, new_model)
    assert result.verification.preserved
    ports = {p["name"]: p for p in result.report()["ports"] if p["kind"] == "input"}
    assert ports["obs.wind"]["status"] == "new" and ports["obs.camera"]["new_units"] == ["3"]
    o_old = sample(old.observation_space, 4, np.random.default_rng(0))
    o_new = widen(o_old, new.observation_space)
    compare_graphs(old_model, result.model, o_old, o_new, None, None, "PPO")
    cs.load_weights(new, result.model)
    compare_agents(old, new, o_old, o_new, None, None)
    new.learn(total_timesteps=16)
