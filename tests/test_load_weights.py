"""One load_weights contract across the converters (torch, keras, sb3): each takes a path, an
onnx.ModelProto or the Result of onnx_surgery.surgery; sb3's continue_from= needs a Result only
because it needs the plan. And the converters' keywords are checked before any export starts.

Slow (about a minute): it imports torch, TensorFlow and SB3 and exports a model with each."""
from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np  # noqa: E402
import onnx  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import onnx_surgery  # noqa: E402
from onnx_surgery.converters import ConversionError  # noqa: E402
from onnx_surgery.converters import torch as ct  # noqa: E402


def _sources(result, tmp_path):
    """The three forms of the same surgery result."""
    path = tmp_path / "result.onnx"
    result.save(path)
    return {"path": path, "str": str(path), "ModelProto": onnx.load(path), "Result": result}


FORMS = ["path", "str", "ModelProto", "Result"]


def _mlp(n_in: int, hidden: int) -> torch.nn.Module:
    torch.manual_seed(n_in + hidden)
    return torch.nn.Sequential(torch.nn.Linear(n_in, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 2))


@pytest.fixture(scope="module")
def torch_surgery(tmp_path_factory):
    old, new = _mlp(2, 4), _mlp(2, 8)
    x = torch.zeros(1, 2)
    res = onnx_surgery.surgery(ct.export(old, x, dynamo=False), ct.export(new, x, dynamo=False))
    return old, res


@pytest.mark.parametrize("form", FORMS)
def test_torch_load_weights_takes_every_form(torch_surgery, form, tmp_path):
    old, res = torch_surgery
    target = _mlp(2, 8)
    loaded = ct.load_weights(target, _sources(res, tmp_path)[form])
    assert loaded
    x = torch.randn(5, 2)
    with torch.no_grad():
        assert float((target(x) - old(x)).abs().max()) <= 1e-5


@pytest.mark.parametrize("form", FORMS)
def test_keras_load_weights_takes_every_form(form, tmp_path):
    import keras

    from onnx_surgery.converters import keras as ck

    def dense(hidden: int) -> keras.Model:
        keras.utils.set_random_seed(hidden)
        inp = keras.Input((3,), name="obs")
        x = keras.layers.Dense(hidden, activation="relu", name="fc1")(inp)
        return keras.Model(inp, keras.layers.Dense(2, name="q")(x))
    old, new = dense(4), dense(8)
    res = onnx_surgery.surgery(ck.export(old), ck.export(new))
    ck.load_weights(new, _sources(res, tmp_path)[form])
    x = np.random.default_rng(0).standard_normal((5, 3)).astype(np.float32)
    assert float(np.abs(np.asarray(new(x)) - np.asarray(old(x))).max()) <= 1e-5


@pytest.fixture(scope="module")
def sb3_surgery():
    import gymnasium as gym
    from stable_baselines3 import DQN

    from onnx_surgery.converters import sb3 as cs

    def dqn(hidden: int):
        return DQN("MlpPolicy", gym.make("CartPole-v1"), policy_kwargs=dict(net_arch=[hidden]), buffer_size=100,
                   learning_starts=0, seed=hidden)
    old, new = dqn(8), dqn(16)
    res = onnx_surgery.surgery(cs.export(old, dynamo=False), cs.export(new, dynamo=False))
    return dqn, old, res


@pytest.mark.parametrize("form", FORMS)
def test_sb3_load_weights_takes_every_form(sb3_surgery, form, tmp_path):
    from onnx_surgery.converters import sb3 as cs
    dqn, old, res = sb3_surgery
    new = dqn(16)
    cs.load_weights(new, _sources(res, tmp_path)[form])
    obs = torch.randn(5, 4)
    with torch.no_grad():
        assert float((new.policy.q_net(obs) - old.policy.q_net(obs)).abs().max()) <= 1e-5


def test_sb3_continue_from_needs_the_result_for_its_plan(sb3_surgery, tmp_path):
    from onnx_surgery.converters import sb3 as cs
    dqn, old, res = sb3_surgery
    for form in ("path", "ModelProto"):
        with pytest.raises(ConversionError, match="needs the surgery's Result"):
            cs.load_weights(dqn(16), _sources(res, tmp_path)[form], continue_from=old)
    done = cs.load_weights(dqn(16), res, continue_from=old, replay_buffer=False)
    assert isinstance(done, dict)


def test_a_conversion_error_is_the_tools_own_error():
    assert issubclass(ConversionError, onnx_surgery.SurgeryError) and issubclass(ConversionError, ValueError)
    with pytest.raises(ConversionError, match="got int"):
        ct.load_weights(_mlp(2, 4), 3)


# (export keywords out of range: refused before the exporter runs)
TORCH_EXPORT_CASES = [
    (dict(units={"obs": ["a", "a"]}), "'a' is listed twice"),
    (dict(units={"obs": "ab"}), "must be a list of ids"),
    (dict(units=["obs"]), "must be a mapping"),
    (dict(input_names=["x", "x"]), "'x' is listed twice"),
    (dict(output_names=[""]), "must be a non-empty string"),
    (dict(dynamo="yes"), "dynamo='yes': must be True or False"),
    (dict(check=0), "check=0: must be True or False"),
    (dict(opset_version=3), "opset_version=3: must be at least 7"),
    (dict(opset_version=999), "knows opsets up to"),
    (dict(opset_version=17.0), "must be an integer"),
    (dict(dynamic_batch="batch"), "dynamic_batch='batch'"),
]


@pytest.mark.parametrize("kw,needle", TORCH_EXPORT_CASES, ids=[next(iter(k)) + str(i) for i, (k, _) in
                                                              enumerate(TORCH_EXPORT_CASES)])
def test_torch_export_keywords(kw, needle, monkeypatch):
    monkeypatch.setattr(ct, "_run_exporter", lambda *a, **k: pytest.fail("the exporter ran"))
    with pytest.raises(ConversionError) as exc:
        ct.export(_mlp(2, 4), torch.zeros(1, 2), **kw)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("kw,needle", [(dict(strict="no"), "strict='no'"), (dict(strict=None), "strict=None")])
def test_torch_load_weights_keywords(kw, needle, torch_surgery):
    with pytest.raises(ConversionError, match=needle):
        ct.load_weights(_mlp(2, 8), torch_surgery[1], **kw)


def test_sb3_keywords(sb3_surgery):
    from onnx_surgery.converters import sb3 as cs
    dqn, old, res = sb3_surgery
    for kw, needle in [(dict(reset_optimizer="no"), "reset_optimizer='no'"), (dict(strict=1), "strict=1")]:
        with pytest.raises(ConversionError, match=needle):
            cs.load_weights(dqn(16), res, **kw)
    with pytest.raises(ConversionError, match="replay_buffer='yes'"):
        cs.load_weights(dqn(16), res, continue_from=old, replay_buffer="yes")
    for kw, needle in [(dict(action_units=["l", "l"]), "'l' is listed twice"), (dict(obs_units="abcd"), "list of ids"),
                       (dict(dynamo=None), "dynamo=None")]:
        with pytest.raises(ConversionError, match=needle):
            cs.export(old, **kw)


def test_keras_export_keywords():
    import keras

    from onnx_surgery.converters import keras as ck
    inp = keras.Input((3,), name="obs")
    model = keras.Model(inp, keras.layers.Dense(2, name="q")(inp))
    for kw, needle in [(dict(opset=2), "opset=2"), (dict(fuse_gru="yes"), "fuse_gru='yes'"),
                       (dict(inputs_as_nchw="obs"), "list of names"), (dict(units={"obs": [1, 1, 2]}), "listed twice")]:
        with pytest.raises(ConversionError, match=needle):
            ck.export(model, **kw)
