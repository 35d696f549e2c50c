"""onnx_surgery.converters.rllib: RLlib RLModules through a surgery, and an Algorithm trained on after it.

Slow-ish (about 60 s CPU): Ray starts once for the file (a module fixture, one local CPU, no
dashboard, no env runner processes) and two small PPO agents train a few iterations."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import ray  # the rllib extra
import torch

import onnx_surgery
from onnx_surgery.converters import ConversionError
from onnx_surgery.converters import rllib as cr


pytestmark = pytest.mark.usefixtures("one_torch_thread")

SEEN = [1, 2]  # the old agent's sensors: cart velocity and pole angle
NAMES = ["cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"]


class Sensors(gym.ObservationWrapper):
    """CartPole seen through two of its four observations."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        box = env.observation_space
        self.observation_space = gym.spaces.Box(box.low[SEEN], box.high[SEEN], dtype=np.float32)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        return obs[SEEN].astype(np.float32)


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    from ray.tune.registry import register_env

    ray.init(
        num_cpus=1,
        include_dashboard=False,
        log_to_driver=False,
        logging_level="ERROR",
        _temp_dir=str(tmp_path_factory.mktemp("ray")),
    )
    register_env("CartPole2", lambda cfg: Sensors(gym.make("CartPole-v1")))
    yield
    ray.shutdown()


def _ppo(env: str, hidden: int):
    from ray.rllib.algorithms.ppo import PPOConfig

    return (
        PPOConfig()
        .environment(env)
        .env_runners(num_env_runners=0)
        .training(train_batch_size=256, minibatch_size=64, num_epochs=2, lr=1e-3)
        .rl_module(model_config={"fcnet_hiddens": [hidden]})
        .debugging(seed=0)
    )


def _module(config, obs_space, act_space, **model):
    """A bare RLModule of an algorithm's default class (no Ray needed)."""
    spec = config.get_default_rl_module_spec()
    spec.observation_space, spec.action_space = obs_space, act_space
    spec.model_config = dict(config.model_config, **model)
    return spec.build()


def _logits(module, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return module.forward_inference({"obs": torch.from_numpy(obs)})["action_dist_inputs"].numpy()


def test_ppo_surgery_then_training_on(local_ray, tmp_path):
    from ray.rllib.algorithms.algorithm import Algorithm

    old = _ppo("CartPole2", 32).build_algo()
    new = _ppo("CartPole-v1", 64).build_algo()
    try:
        for _ in range(2):
            old.train()
        cr.export(old, tmp_path / "old.onnx", obs_units=[NAMES[i] for i in SEEN])
        cr.export(new, tmp_path / "new.onnx", obs_units=NAMES)
        result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
        assert result.verification.preserved
        carried = cr.load_weights(new, result, continue_from=old)
        assert len(carried["optimizer"]["carried"]) == 8 and carried["optimizer"]["fresh"] == []

        # the new agent computes the old one's function on the shared inputs
        obs = np.random.default_rng(0).normal(size=(32, 4)).astype(np.float32)
        diff = np.abs(_logits(old.get_module(), obs[:, SEEN]) - _logits(new.get_module(), obs)).max()
        assert diff <= 1e-5, diff
        # the learner and the env runner hold the same weights
        learner = cr.module_state(new)
        runner = new.env_runner.module.state_dict()
        assert runner.keys() <= learner.keys()
        for name, value in runner.items():
            np.testing.assert_array_equal(value.numpy(), learner[name], err_msg=name)
        # Adam's moments of a shared position are the old ones, of a new position zero
        old_opt = old.learner_group.get_state()["learner"]["optimizer"]
        new_opt = new.learner_group.get_state()["learner"]["optimizer"]
        (old_state,) = (v["state"]["state"] for v in old_opt.values())
        (new_state,) = (v["state"]["state"] for v in new_opt.values())
        w_old, w_new = old_state[0]["exp_avg"], new_state[0]["exp_avg"]  # the actor's first layer
        assert w_new.shape == (64, 4)
        np.testing.assert_allclose(w_new[:32][:, SEEN], w_old)
        assert not w_new[32:].any() and not w_new[:, [0, 3]].any()

        new.train()
        saved = new.save_to_path(str(tmp_path / "checkpoint"))
        restored = Algorithm.from_checkpoint(saved)
        try:
            back, now = cr.module_state(restored), cr.module_state(new)
            assert back.keys() == now.keys()
            for name, value in now.items():
                np.testing.assert_array_equal(back[name], value, err_msg=name)
        finally:
            restored.stop()
    finally:
        old.stop()
        new.stop()


@pytest.mark.parametrize("algo", ["PPO", "APPO", "DQN", "SAC"])
def test_identity_round_trip(algo, tmp_path):
    from ray.rllib.algorithms.appo import APPOConfig
    from ray.rllib.algorithms.dqn import DQNConfig
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.algorithms.sac import SACConfig

    config = {"PPO": PPOConfig, "APPO": APPOConfig, "DQN": DQNConfig, "SAC": SACConfig}[algo]()
    obs_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    act_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32) if algo == "SAC" else gym.spaces.Discrete(2)
    torch.manual_seed(0)
    trained = _module(config, obs_space, act_space, fcnet_hiddens=[8])
    torch.manual_seed(1)
    fresh = _module(config, obs_space, act_space, fcnet_hiddens=[8])
    for m in (trained, fresh):
        if hasattr(m, "make_target_networks"):
            m.make_target_networks()
    cr.export(trained, tmp_path / "a.onnx")
    result = onnx_surgery.surgery(tmp_path / "a.onnx", tmp_path / "a.onnx")
    assert result.verification.preserved
    loaded = cr.load_weights(fresh, result)
    assert loaded
    want, got = trained.state_dict(), fresh.state_dict()
    for name in want:
        if "target" not in name:
            torch.testing.assert_close(got[name], want[name], rtol=0, atol=0, msg=name)
    for online, target in fresh.get_target_network_pairs() if hasattr(fresh, "get_target_network_pairs") else []:
        for a, b in zip(online.parameters(), target.parameters()):
            torch.testing.assert_close(a, b)  # the targets follow the loaded networks


def test_cnn_encoder_exports_with_channel_units(tmp_path):
    from ray.rllib.algorithms.ppo import PPOConfig

    space = gym.spaces.Box(0.0, 1.0, (12, 12, 3), np.float32)
    module = _module(PPOConfig(), space, gym.spaces.Discrete(3), conv_filters=[[4, [3, 3], 2]], fcnet_hiddens=[8])
    model = cr.export(module, tmp_path / "cnn.onnx", obs_units=["r", "g", "b"])
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["onnx_surgery.axis.obs"] == "3"
    result = onnx_surgery.surgery(tmp_path / "cnn.onnx", tmp_path / "cnn.onnx")
    assert result.verification.preserved


def test_lstm_encoder_grows_with_its_state():
    from ray.rllib.algorithms.ppo import PPOConfig

    def build(n: int, cells: int, seed: int):
        torch.manual_seed(seed)
        space = gym.spaces.Box(-1.0, 1.0, (n,), np.float32)
        return _module(
            PPOConfig(), space, gym.spaces.Discrete(2), use_lstm=True, lstm_cell_size=cells, fcnet_hiddens=[8]
        )

    old, new = build(3, 8, 0), build(4, 16, 1)
    a = cr.export(old, obs_units=["x", "y", "z"])
    b = cr.export(new, obs_units=["x", "y", "z", "w"])
    assert [i.name for i in a.graph.input] == [
        "obs",
        "state_in.actor.h",
        "state_in.actor.c",
        "state_in.critic.h",
        "state_in.critic.c",
    ]
    result = onnx_surgery.surgery(a, b)
    assert result.verification.preserved
    cr.load_weights(new, result)
    obs = torch.randn(2, 5, 4)

    def run(module, x):
        state = {
            k: {n: torch.zeros(2, *torch.as_tensor(v).shape) for n, v in s.items()}
            for k, s in module.get_initial_state().items()
        }
        with torch.no_grad():
            return module.forward_train({"obs": x, "state_in": state})["action_dist_inputs"]

    torch.testing.assert_close(run(new, obs), run(old, obs[..., :3]), rtol=0, atol=1e-5)


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_bad_input_is_one_line():
    from ray.rllib.algorithms.dqn import DQNConfig
    from ray.rllib.algorithms.ppo import PPO, PPOConfig
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule

    space, actions = gym.spaces.Box(-1.0, 1.0, (3,), np.float32), gym.spaces.Discrete(2)
    # an old API stack agent (not built: the check reads its config)
    old_stack = PPO.__new__(PPO)
    old_stack.config = PPOConfig().api_stack(
        enable_rl_module_and_learner=False, enable_env_runner_and_connector_v2=False
    )
    with pytest.raises(ConversionError) as exc:
        cr.export(old_stack)
    assert "old API stack" in _one_line(exc) and "supported:" in str(exc.value)
    # a stateful module other than PPO's
    lstm = _module(DQNConfig(), space, actions, use_lstm=True, lstm_cell_size=8)
    with pytest.raises(ConversionError) as exc:
        cr.export(lstm)
    assert "stateful" in _one_line(exc)

    # a module the exporter cannot trace: control flow on the observations' values
    class Branchy(DefaultPPOTorchRLModule):
        def _forward_train(self, batch, **kwargs):
            out = super()._forward_train(batch, **kwargs)
            if bool(batch["obs"].sum() > 0):
                out["action_dist_inputs"] = out["action_dist_inputs"] * 2
            return out

    spec = PPOConfig().get_default_rl_module_spec()
    spec.module_class, spec.observation_space, spec.action_space = Branchy, space, actions
    spec.model_config = dict(PPOConfig().model_config, fcnet_hiddens=[8])
    with pytest.raises(ConversionError) as exc:
        cr.export(spec.build())
    assert "supported:" in _one_line(exc)
    # a multi-agent module dict: one model per module id
    a, b = (_module(PPOConfig(), space, actions, fcnet_hiddens=[8]) for _ in range(2))
    multi = MultiRLModule(rl_module_specs={})
    multi.add_module("a", a)
    multi.add_module("b", b)
    with pytest.raises(ConversionError) as exc:
        cr.export(multi)
    assert "module_id=" in _one_line(exc)
    assert cr.export(multi, module_id="b").graph.input[0].name == "obs"
    with pytest.raises(ConversionError) as exc:
        cr.export(object())
    assert "expected an RLlib" in _one_line(exc)
