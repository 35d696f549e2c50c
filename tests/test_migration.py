"""Across frameworks: export with converters, onnx_surgery.surgery, load the result back.

Slow (about 20 s of CPU): torch, Keras and SB3 models trained or built, exported and loaded back."""
from __future__ import annotations

import os
import warnings

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import gymnasium as gym  # noqa: E402
import keras  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402
from torch_models import TorchCNN, TorchMLP  # noqa: E402

import onnx_surgery  # noqa: E402
from onnx_surgery.converters import keras as ck  # noqa: E402
from onnx_surgery.converters import sb3 as cs  # noqa: E402
from onnx_surgery.converters import torch as ct  # noqa: E402

warnings.filterwarnings("ignore")
TOL = dict(rtol=1e-5, atol=1e-5)
pytestmark = pytest.mark.usefixtures("one_torch_thread")
L = keras.layers



def keras_mlp(n_in, hidden, n_out=3, seed=0):
    keras.utils.set_random_seed(seed)
    inp = keras.Input((n_in,), name="obs")
    x = L.Dense(hidden, activation="relu", name="fc1")(inp)
    x = L.Dense(hidden, activation="tanh", name="fc2")(x)
    model = keras.Model(inp, L.Dense(n_out, name="q")(x))
    rng = np.random.default_rng(seed)  # trained-looking, non-zero biases
    model.set_weights([rng.uniform(-0.5, 0.5, w.shape).astype(np.float32) for w in model.get_weights()])
    return model



def keras_cnn(seed=0):
    keras.utils.set_random_seed(seed)
    inp = keras.Input((7, 7, 2), name="img")
    x = L.Conv2D(4, 3, activation="relu", name="conv1")(inp)
    x = L.Conv2D(3, 3, padding="same", name="conv2")(x)
    x = L.GlobalAveragePooling2D()(x)
    model = keras.Model(inp, L.Dense(2, name="out")(x))
    rng = np.random.default_rng(seed)
    model.set_weights([rng.uniform(-0.5, 0.5, w.shape).astype(np.float32) for w in model.get_weights()])
    return model


def torch_forward(module, x):
    with torch.no_grad():
        return module(torch.as_tensor(x)).numpy()


def check_preserved(result):
    assert result.verification is not None and result.verification.preserved, str(result)


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_keras_mlp_into_torch_with_more_inputs_and_units(dynamo, tmp_path):
    old = keras_mlp(4, 8)
    ck.export(old, tmp_path / "old.onnx")
    torch.manual_seed(0)
    new = TorchMLP(6, 10).eval()  # 2 observations appended, 2 hidden units more
    ct.export(new, (torch.randn(2, 6),), tmp_path / "new.onnx", dynamo=dynamo,
              output_names=["output_0"])
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    check_preserved(result)
    result.save(tmp_path / "result.onnx")
    ct.load_weights(new, tmp_path / "result.onnx")
    x = np.random.default_rng(0).standard_normal((9, 4)).astype(np.float32)
    x_new = np.concatenate([x, np.zeros((9, 2), np.float32)], axis=1)
    np.testing.assert_allclose(torch_forward(new, x_new), old(x).numpy(), **TOL)
    # the copied block arrives transposed: keras kernel [in, out] -> torch weight [out, in]
    np.testing.assert_allclose(new.fc1.weight.detach().numpy()[:8, :4], old.get_layer("fc1").kernel.numpy().T)


def test_keras_cnn_into_torch(tmp_path):
    old = keras_cnn()
    # the ONNX input is made channels-first like torch's (tf2onnx adds the Transpose)
    ck.export(old, tmp_path / "old.onnx", inputs_as_nchw=["img"])
    torch.manual_seed(0)
    new = TorchCNN(filters=6).eval()  # two more filters in conv1
    ct.export(new, (torch.randn(2, 2, 7, 7),), tmp_path / "new.onnx", output_names=["output_0"])
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    check_preserved(result)
    ct.load_weights(new, result.model)
    x = np.random.default_rng(1).standard_normal((4, 7, 7, 2)).astype(np.float32)  # NHWC for Keras
    np.testing.assert_allclose(torch_forward(new, x.transpose(0, 3, 1, 2)), old(x).numpy(), **TOL)
    # HWIO -> OIHW
    np.testing.assert_allclose(new.conv1.weight.detach().numpy()[:4],
                               old.get_layer("conv1").kernel.numpy().transpose(3, 2, 0, 1))


def test_torch_mlp_into_keras(tmp_path):
    torch.manual_seed(0)
    old = TorchMLP(4, 8).eval()
    ct.export(old, (torch.randn(2, 4),), tmp_path / "old.onnx", output_names=["output_0"])
    new = keras_mlp(5, 12, seed=3)  # one observation appended, 4 hidden units more
    ck.export(new, tmp_path / "new.onnx")
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    check_preserved(result)
    ck.load_weights(new, result.model)
    x = np.random.default_rng(2).standard_normal((6, 4)).astype(np.float32)
    x_new = np.concatenate([x, np.zeros((6, 1), np.float32)], axis=1)
    np.testing.assert_allclose(new(x_new).numpy(), torch_forward(old, x), **TOL)


class TwoObservations(gym.ObservationWrapper):
    """CartPole with only the cart position and the pole angle."""

    def __init__(self, env):
        super().__init__(env)
        box = env.observation_space
        self.observation_space = gym.spaces.Box(box.low[[0, 2]], box.high[[0, 2]], dtype=np.float32)

    def observation(self, obs):
        return obs[[0, 2]].astype(np.float32)


def test_sb3_dqn_cartpole_two_to_four_observations(tmp_path):
    old = DQN("MlpPolicy", TwoObservations(gym.make("CartPole-v1")), policy_kwargs=dict(net_arch=[16]),
              learning_starts=0, buffer_size=200, batch_size=8, seed=0)
    old.learn(total_timesteps=32)  # a little training
    cs.export(old, tmp_path / "old.onnx", obs_units=["x", "theta"])
    new = DQN("MlpPolicy", gym.make("CartPole-v1"), policy_kwargs=dict(net_arch=[16]),
              learning_starts=0, buffer_size=200, batch_size=8, seed=1)
    cs.export(new, tmp_path / "new.onnx", obs_units=["x", "x_dot", "theta", "theta_dot"])
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    check_preserved(result)
    result.save(tmp_path / "result.onnx")
    cs.load_weights(new, tmp_path / "result.onnx")

    obs = np.random.default_rng(0).standard_normal((8, 4)).astype(np.float32)
    only_shared = obs.copy()
    only_shared[:, [1, 3]] = 0.0  # new observations start with no influence
    with torch.no_grad():
        q_new = new.q_net(torch.as_tensor(only_shared)).numpy()
        q_old = old.q_net(torch.as_tensor(obs[:, [0, 2]])).numpy()
        q_target = new.q_net_target(torch.as_tensor(only_shared)).numpy()
    np.testing.assert_allclose(q_new, q_old, **TOL)
    np.testing.assert_allclose(q_target, q_old, **TOL)
    new.learn(total_timesteps=16)  # and training continues


def test_recurrent_ppo_more_observations_and_a_wider_lstm(tmp_path):
    """sb3-contrib RecurrentPPO: 2 -> 4 observations and LSTM 8 -> 12 units, through export, surgery, load."""
    from sb3_contrib import RecurrentPPO
    kwargs = dict(n_steps=16, batch_size=16, n_epochs=1)
    old = RecurrentPPO("MlpLstmPolicy", TwoObservations(gym.make("CartPole-v1")), seed=0,
                       policy_kwargs=dict(lstm_hidden_size=8, net_arch=[16]), **kwargs)
    new = RecurrentPPO("MlpLstmPolicy", gym.make("CartPole-v1"), seed=1,
                       policy_kwargs=dict(lstm_hidden_size=12, net_arch=[16]), **kwargs)
    cs.export(old, tmp_path / "old.onnx", obs_units=["x", "theta"])
    cs.export(new, tmp_path / "new.onnx", obs_units=["x", "x_dot", "theta", "theta_dot"])
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    check_preserved(result)
    result.save(tmp_path / "result.onnx")
    cs.load_weights(new, tmp_path / "result.onnx")
    obs = np.random.default_rng(0).standard_normal((5, 4)).astype(np.float32)
    obs[:, [1, 3]] = 0.0
    start = np.ones(5, dtype=bool)
    a_old, _ = old.predict(obs[:, [0, 2]], episode_start=start, deterministic=True)
    a_new, _ = new.predict(obs, episode_start=start, deterministic=True)
    np.testing.assert_array_equal(a_old, a_new)
    new.learn(total_timesteps=16)
