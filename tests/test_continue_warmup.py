"""Issue 22 point 4: the levers of continue_from for the first PPO updates after a surgery
(converters.sb3_warmup): a learning-rate warm-up, the copied weights frozen, a value-function warm-up.
Each is asserted on what it does to one update (n_steps 32: one learn(32) is one update)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import DQN, PPO
from toy_env import Toy

import onnx_surgery
from onnx_surgery.converters import ConversionError
from onnx_surgery.converters import sb3 as cs

warnings.filterwarnings("ignore")
OLD_OBS, NEW_OBS, ACTS = ["a", "b", "c"], ["a", "d", "b", "c"], ["l", "r"]   # d is new


def ppo(n_obs: int, seed: int, **kw) -> PPO:
    return PPO("MlpPolicy", Toy(spaces.Box(-1.0, 1.0, (n_obs,), np.float32), spaces.Discrete(2)), seed=seed,
               n_steps=32, batch_size=16, n_epochs=2, device="cpu", policy_kwargs=dict(net_arch=[8]), **kw)


def pair(**kw):
    old = ppo(3, 0)
    old.learn(32)
    new = ppo(4, 1, **kw)
    res = onnx_surgery.surgery(cs.export(old, None, dynamo=False, obs_units=OLD_OBS, action_units=ACTS),
                               cs.export(new, None, dynamo=False, obs_units=NEW_OBS, action_units=ACTS))
    return old, new, res


def params(algo) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in algo.policy.named_parameters()}


def update(algo) -> None:
    algo.learn(32, reset_num_timesteps=False)


def test_freeze_copied_holds_the_old_positions_for_n_updates():
    old, new, res = pair()
    done = cs.load_weights(new, res, continue_from=old, freeze_copied=1)
    first = "mlp_extractor.policy_net.0.weight"
    w0 = params(new)
    # the new observation d is column 1 of the first layers; every other position came from old
    assert done["warmup"]["freeze_copied"]["updates"] == 1
    update(new)
    w1 = params(new)
    keep = [0, 2, 3]
    assert torch.equal(w1[first][:, keep], w0[first][:, keep])
    assert not torch.equal(w1[first][:, 1], w0[first][:, 1])            # the new column trained
    assert torch.equal(w1["action_net.weight"], w0["action_net.weight"])  # wholly copied: held
    update(new)                                                        # the lever is over
    w2 = params(new)
    assert not torch.equal(w2[first][:, keep], w1[first][:, keep])
    assert not torch.equal(w2["action_net.weight"], w1["action_net.weight"])


def test_value_warmup_trains_only_the_value_function_first():
    old, new, res = pair()
    done = cs.load_weights(new, res, continue_from=old, value_warmup=1)
    assert done["warmup"]["value_warmup"]["held"] == sum(
        p.numel() for n, p in new.policy.named_parameters() if "value" not in n)
    w0 = params(new)
    update(new)
    w1 = params(new)
    for n in w0:
        moved = not torch.equal(w0[n], w1[n])
        assert moved == ("value" in n), n
    update(new)
    w2 = params(new)
    assert not torch.equal(w2["action_net.weight"], w1["action_net.weight"])


def test_lr_warmup_scales_the_rate_for_n_updates_then_restores_it():
    old, new, res = pair(learning_rate=1e-3)
    cs.load_weights(new, res, continue_from=old, lr_warmup=2, lr_warmup_scale=0.25)
    seen: list[float] = []
    new.policy.optimizer.register_step_pre_hook(lambda opt, a, k: seen.append(opt.param_groups[0]["lr"]))
    for _ in range(3):
        update(new)
    per_update = 2 * 2                                   # n_epochs x (32 / 16) minibatches
    assert seen == pytest.approx([2.5e-4] * 2 * per_update + [1e-3] * per_update)
    assert new.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    w = params(new)
    update(new)                                          # over: the rate is the agent's own again
    assert seen[-1] == pytest.approx(1e-3) and not all(torch.equal(w[n], v) for n, v in params(new).items())


def test_levers_off_by_default_and_refused_when_wrong():
    old, new, res = pair()
    done = cs.load_weights(new, res, continue_from=old)
    assert "warmup" not in done and not new.policy.optimizer._optimizer_step_pre_hooks
    for kw, msg in ((dict(freeze_copied=-1), "freeze_copied= takes a number of updates"),
                    (dict(value_warmup=True), "value_warmup= takes a number of updates"),
                    (dict(lr_warmup=1, lr_warmup_scale=2.0), r"lr_warmup_scale= takes a number in \(0, 1\]")):
        with pytest.raises(ConversionError, match=msg):
            cs.load_weights(new, res, continue_from=old, **kw)
    dqn_old = DQN("MlpPolicy", Toy(spaces.Box(-1.0, 1.0, (3,), np.float32), spaces.Discrete(2)), device="cpu")
    dqn_new = DQN("MlpPolicy", Toy(spaces.Box(-1.0, 1.0, (3,), np.float32), spaces.Discrete(2)), device="cpu")
    r = onnx_surgery.surgery(cs.export(dqn_old, None, dynamo=False), cs.export(dqn_new, None, dynamo=False))
    with pytest.raises(ConversionError, match="count PPO/A2C updates; a DQN has none"):
        cs.load_weights(dqn_new, r, continue_from=dqn_old, lr_warmup=1)
