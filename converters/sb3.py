"""Stable-Baselines3 / sb3-contrib <-> annotated ONNX (through ``converters.torch``).

Algorithms (``SUPPORTED``) and the graph each one becomes.  Every graph reads
the raw observation, SB3's preprocessing included (uint8 images / 255), so it
is the policy's own function of what the environment returns:

``DQN``, ``QRDQN``
    the Q network: input ``obs``, output ``q`` [B, actions] (QR-DQN:
    ``quantiles`` [B, n_quantiles * actions], quantile k of action a in
    column ``k * actions + a``, unit ids ``"<action>:q<k>"``).
``PPO``, ``A2C``, ``MaskablePPO``
    features extractor(s), ``mlp_extractor``, ``action_net`` and ``value_net``:
    outputs ``action_logits`` (``action_mean`` for a Box action space; the
    masks of MaskablePPO are applied outside the network) and ``value``.  A
    Box policy's ``log_std`` is a free parameter, not part of the graph: a plain
    ``load_weights`` leaves it as the new agent has it, ``continue_from`` copies
    the old values of the surviving action units (``converters.sb3_continue``).
``SAC``, ``TQC``
    the actor and every critic: inputs ``obs`` and ``actions`` (what the
    critics read beside the observation, so a new action dimension is a new
    unit there too); outputs ``action_mean`` (before the tanh squashing),
    ``action_log_std`` (clamped as SB3 does) and ``q0``, ``q1``, ... one per
    critic ([B, 1]; TQC: [B, n_quantiles]).
``TD3``, ``DDPG``
    the same with the deterministic actor: outputs ``action`` (tanh, in
    [-1, 1]) and ``q0``, ...
``RecurrentPPO`` (``MlpLstmPolicy``, ``CnnLstmPolicy``, ``MultiInputLstmPolicy``)
    a single-step graph, the one ``model.predict`` runs per environment step:
    inputs ``obs``, ``h_pi``, ``c_pi`` [n_lstm_layers, B, H], ``h_vf``,
    ``c_vf`` (only with a separate critic LSTM, the default) and
    ``episode_start`` [B] (1.0 resets the states, as in SB3); outputs
    ``action_logits``/``action_mean``, ``value``, ``h_pi_out``, ``c_pi_out``
    (and ``h_vf_out``, ``c_vf_out``).

Policies: ``MlpPolicy``; ``CnnPolicy`` (NatureCNN; the input is the image
SB3's VecTransposeImage makes channel-first, [B, C, H, W], its unit axis is the
channel axis 1 and is declared in the metadata: more stacked frames or
channels are new input units); ``MultiInputPolicy`` (CombinedExtractor): one
graph input per Dict key, named ``obs.<key>``, so a new key is a new graph
input (it starts with zero influence), a removed key is reported, and a key
whose Box grows gains units.  Shared and separate features extractors both.

Layer ids name each layer by its role, not by its position in an
``nn.Sequential``: the k-th Linear of a hidden stack is ``<stack>.hidden<k>``,
the last Linear of a network that ends in its output (``q_net``,
``quantile_net``, the critics ``qf<i>``, TD3's ``mu``) is ``<stack>.out``, the
k-th Conv2d ``<stack>.conv<k>``.  So ``net_arch=[8]`` to ``[8, 8]`` keeps
``q_net.out`` the output layer and makes ``q_net.hidden1`` a new layer.  Ids:
``q_net.hidden0``, ``q_net.out``, ``mlp_extractor.policy_net.hidden0``,
``mlp_extractor.value_net.hidden0``, ``action_net``, ``value_net``,
``actor.latent_pi.hidden0``, ``actor.mu`` (SAC) or ``actor.mu.out`` (TD3),
``actor.log_std``, ``critic.qf0.hidden0``, ``critic.qf0.out``,
``features_extractor.cnn.conv0`` .. ``conv2``,
``features_extractor.linear.hidden0``,
``features_extractor.extractors.<key>.cnn.conv0``, ``lstm_actor``,
``lstm_critic``, ``critic`` (RecurrentPPO's Linear critic).  Separate
extractors are ``pi_features_extractor.*`` / ``vf_features_extractor.*``
(on-policy) or ``actor.features_extractor.*`` / ``critic.features_extractor.*``.

Unit ids default from the gymnasium spaces: positional along the feature
axis of every observation input (the channel axis of an image); the action
output of Discrete(n) "0".."n-1", of a 1-D Box positional.  ``obs_units`` is a
list (or, for a Dict space, ``{key: list}``); ``action_units`` a list.

``load_weights(algo, result)`` loads a surgery's result (a path, an
``onnx.ModelProto`` or the ``onnx_surgery.Result`` itself, as every converter's
``load_weights`` accepts) into the policy, copies the networks into their targets (``q_net_target``,
``quantile_net_target``, ``critic_target``, ``actor_target``) and recreates
each optimiser with a fresh state (the old Adam moments belong to other
weights).  When the surgery changed the spaces, build a NEW algorithm on the
new environment and load the result into it.  ``remap_vecnormalize`` carries a
saved ``VecNormalize``'s observation statistics through the same surgery.

Trust: an SB3 ``.zip`` (loaded by SB3's ``PPO.load`` and friends, which unpickle
parts of it) and a saved ``VecNormalize`` (a pickle, unpickled by
``remap_vecnormalize``) run code when they are loaded.  They are the user's own
files, never untrusted input: this module loads nothing else but ONNX models,
which the core reads without running code (docs/THREAT_MODEL.md).

Anything else (another algorithm, a custom features extractor that does not
export, Discrete observations) is a one-line ConversionError naming what is
supported: export the policy's modules with ``converters.torch`` instead.
"""

from __future__ import annotations

import copy
import pickle
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import onnx
import torch
from torch import nn

from onnx_surgery import contract

from . import ConversionError, roles
from . import _common as C
from . import torch as _ct
from .sb3_policies import HELP, MAX_INPUTS, POLICIES, SUPPORTED, Spec, example_obs, load_policy, policy_spec

__all__ = ["export", "load_weights", "remap_vecnormalize", "SUPPORTED", "POLICIES", "ConversionError"]

# networks that end in their output layer: their last Linear is "<name>.out"
_OUTPUT_STACKS = re.compile(r"(^|\.)(q_net|quantile_net|qf\d+|mu)$")


def _default_units(space: Any) -> list[str] | None:
    import gymnasium as gym

    if isinstance(space, gym.spaces.Discrete):
        return [str(i) for i in range(int(space.n))]
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        return [str(i) for i in range(int(space.shape[0]))]
    return None


def role_names(module: nn.Module) -> dict[str, str]:
    """Module name -> role name for every Linear / Conv2d inside an nn.Sequential.

    The k-th Linear of a hidden stack is ``<stack>.hidden<k>``, the last Linear of a network that
    ends in its output ``<stack>.out``, the k-th Conv2d ``<stack>.conv<k>``: ids that survive a
    wider layer or an appended hidden layer, where ``nn.Sequential`` positions shift
    (``converters.roles``, with SB3's output stacks).

    Args:
        module: a torch module (an SB3 policy).

    Returns:
        The module name of each such layer -> its role name.

    Examples:
        >>> role_names(DQN("MlpPolicy", "CartPole-v1").policy.q_net)
        {'q_net.0': 'q_net.hidden0', 'q_net.2': 'q_net.hidden1', 'q_net.4': 'q_net.out'}
    """
    return roles.role_names(module, lambda name: bool(_OUTPUT_STACKS.search(name)))


# --------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------


def _obs_unit_lists(spec: Spec, obs_units: Any) -> dict[str, list[str]]:
    if obs_units is None:
        given: dict[Any, Any] = {}
    elif spec.obs[0].key is None:
        if isinstance(obs_units, Mapping):
            raise ConversionError("obs_units is a mapping, but the observation space is not a Dict")
        given = {None: obs_units}
    else:
        if not isinstance(obs_units, Mapping):
            raise ConversionError("the observation space is a Dict: give obs_units as {key: [ids]}")
        unknown = set(obs_units) - {o.key for o in spec.obs}
        if unknown:
            raise ConversionError(
                f"obs_units names {sorted(unknown)}, which are not keys of the "
                f"observation space {[o.key for o in spec.obs]}"
            )
        given = dict(obs_units)
    out: dict[str, list[str]] = {}
    for inp in spec.obs:
        width = int(inp.space.shape[0])  # channels (channel-first) or features
        ids = given.get(inp.key)
        if ids is None:
            ids = [str(i) for i in range(width)]
        ids = [str(u) for u in ids]
        if len(ids) != width:
            what = "channels" if inp.image else "features"
            raise ConversionError(f"{len(ids)} unit ids given for {inp.name!r}, which has {width} {what}")
        out[inp.name] = ids
    return out


def export(
    algo: Any,
    path: Any = None,
    *,
    obs_units: Sequence[Any] | Mapping[str, Sequence[Any]] | None = None,
    action_units: Sequence[Any] | None = None,
    dynamo: bool = True,
) -> onnx.ModelProto:
    """Export an SB3 algorithm's network(s) to an annotated ONNX model (see the module doc).

    One graph that reads the raw observation (SB3's preprocessing included) and holds all the
    algorithm's networks, with role names as layer ids and unit ids from the spaces.

    Args:
        algo: an SB3 or sb3-contrib algorithm (``DQN``, ``PPO``, ``SAC``, ...).
        path: where to save the model; None to only return it.
        obs_units: unit ids of the observation features (a Dict space: ``{key: ids}``);
            positional when absent. With frame stacking, name frames by their age
            (``["t-1", "t"]``) so that the newest frames pair.
        action_units: unit ids of the actions; positional when absent.
        dynamo: True for torch's dynamo exporter, False for the legacy one.

    Returns:
        The annotated model.

    Raises:
        ConversionError: an algorithm, policy or space that is not supported, in one line.

    Examples:
        >>> from onnx_surgery.converters import sb3 as cs
        >>> old = DQN("MlpPolicy", TwoObservations(gym.make("CartPole-v1")))
        >>> model = cs.export(old, "old.onnx", obs_units=["x", "theta"])   # input "obs", output "q"
    """
    C.check_flag(dynamo, "dynamo=")
    if action_units is not None:
        C.check_ids(action_units, "action_units=")
    if isinstance(obs_units, Mapping):
        C.check_units(obs_units, "obs_units=")
    elif obs_units is not None:
        C.check_ids(obs_units, "obs_units=")
    spec = policy_spec(algo)
    kind, module = spec.kind, spec.module
    if len(spec.input_names) > MAX_INPUTS:
        raise ConversionError(
            f"{type(algo).__name__}: {len(spec.input_names)} graph inputs, "
            f"more than the {MAX_INPUTS} this converter exports ({HELP})"
        )
    units = _obs_unit_lists(spec, obs_units)
    actions = list(action_units) if action_units is not None else _default_units(algo.action_space)
    inputs = _example_inputs(algo, spec)
    batch_axes: dict[str, int] = {o.name: 0 for o in spec.obs}
    if kind in ("sac", "tqc", "td3"):
        batch_axes["actions"] = 0
    elif kind == "recurrent":
        batch_axes.update({n: 1 for n in spec.input_names[len(spec.obs) : -1]})
        batch_axes["episode_start"] = 0
    if actions is not None:
        actions = [str(u) for u in actions]
        if kind == "qrdqn":
            n_q = int(algo.policy.n_quantiles)
            units["quantiles"] = [f"{a}:q{k}" for k in range(n_q) for a in actions]
        elif kind in ("sac", "tqc"):
            units.update({"action_mean": actions, "action_log_std": actions, "actions": actions})
        elif kind == "td3":
            units.update({"action": actions, "actions": actions})
        else:
            units[spec.output_names[0]] = actions
    try:
        model = _ct.export(
            module,
            inputs,
            None,
            units=units,
            input_names=spec.input_names,
            output_names=spec.output_names,
            dynamo=dynamo,
            dynamic_batch=batch_axes,
        )
    except ConversionError as exc:
        line = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))  # the exporters colour their messages
        raise ConversionError(f"{type(algo).__name__} with {type(algo.policy).__name__}: {line} ({HELP})") from None
    _check_other_inputs(algo, spec, model)
    roles.relabel(model, role_names(module))
    for inp in spec.obs:  # the unit axis, so that no inference behind the preprocessing is needed
        C.set_meta(model.metadata_props, contract.axis_key(inp.name), str(inp.axis))
    if path is not None:
        C.save_model(model, path)
    return model


def _example_inputs(algo: Any, spec: Spec, batch: int = 2, seed: int = 0) -> tuple:
    """Observations (and actions, or LSTM states and episode starts) for one run of the graph."""
    inputs: tuple = example_obs(algo, spec.obs, batch, seed)
    gen = torch.Generator().manual_seed(seed)
    if spec.kind in ("sac", "tqc", "td3"):
        width = int(np.prod(algo.action_space.shape))
        inputs += (torch.rand(batch, width, generator=gen).to(algo.device) * 2 - 1,)
    elif spec.kind == "recurrent":
        layers, _, hidden = algo.policy.lstm_hidden_state_shape
        n_states = 4 if spec.module.has_vf_states else 2
        inputs += tuple(torch.randn(layers, batch, hidden, generator=gen).to(algo.device) for _ in range(n_states))
        inputs += (torch.tensor([float((seed + i) % 2) for i in range(batch)], device=algo.device),)
    return inputs


def _check_other_inputs(algo: Any, spec: Spec, model: onnx.ModelProto) -> None:
    """The graph must be the policy's function on other observations than the traced ones too:
    the legacy exporter keeps one branch of a custom extractor's control flow on values."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    module = spec.module
    was_training = {m: m.training for m in module.modules()}
    module.eval()
    try:
        for seed in (1, 2, 3):
            inputs = _example_inputs(algo, spec, batch=3, seed=seed)
            if seed == 3:  # all-zero observations too
                inputs = tuple(torch.zeros_like(t) if i < len(spec.obs) else t for i, t in enumerate(inputs))
            with torch.no_grad():
                ref = [r.detach().cpu().numpy() for r in _ct.flatten_tensors(module(*inputs))]
            got = sess.run(None, {n: t.detach().cpu().numpy() for n, t in zip(spec.input_names, inputs)})
            try:
                C.compare_outputs(ref, got, spec.output_names, f"{type(algo).__name__} export")
            except ConversionError:
                raise ConversionError(
                    f"{type(algo).__name__} with {type(algo.policy).__name__}: the exported graph "
                    f"differs from the policy on other observations than the traced ones (control "
                    f"flow on values in a custom features extractor?); try dynamo=True, or {HELP}"
                ) from None
    finally:
        for m, flag in was_training.items():
            m.train(flag)


# --------------------------------------------------------------------------
# load back
# --------------------------------------------------------------------------


def load_weights(
    algo: Any,
    path_or_model: Any,
    *,
    strict: bool = True,
    reset_optimizer: bool = True,
    continue_from: Any = None,
    **carry: Any,
) -> Any:
    """Load a model into ``algo``'s policy: a path, an ``onnx.ModelProto`` or the ``Result`` of
    ``onnx_surgery.surgery`` (the contract of every converter's ``load_weights``).

    All or nothing (see ``converters.torch.load_weights``).  The target networks
    become copies of the loaded ones; every optimiser is recreated with a fresh
    state (``reset_optimizer=False`` keeps them as they are).

    Args:
        algo: the new algorithm, built on the new spaces.
        path_or_model: a path, an ``onnx.ModelProto`` or the ``Result`` of ``onnx_surgery.surgery``.
        strict: a policy tensor without a value, or a mapped one the policy lacks, raises ConversionError.
        reset_optimizer: recreate every optimiser with a fresh state.
        continue_from: the old algorithm: also carry its training state (``converters.sb3_continue``).
            Only this needs the ``Result`` (a file has no plan, and the plan says where each old
            position went).
        **carry: with ``continue_from``, the parts to carry or not (``optimizer``, ``exploration``,
            ``counters``, ``replay_buffer``: True or False); the others follow the recipe.

    Returns:
        The names loaded; with ``continue_from``, what was carried, part by part.

    Raises:
        ConversionError: a tensor that does not fit, or a part that cannot be carried (nothing is loaded).

    Examples:
        >>> result = onnx_surgery.surgery("old.onnx", "new.onnx", perturb="shrink:0.8:0.2")
        >>> done = cs.load_weights(new, result, continue_from=old)   # the recipe
        >>> new.learn(total_timesteps=500)
    """
    C.check_flag(strict, "strict=")
    C.check_flag(reset_optimizer, "reset_optimizer=")
    if continue_from is not None:
        from .sb3_continue import load_continuing

        return load_continuing(algo, path_or_model, continue_from, strict=strict, **carry)
    return load_policy(algo, path_or_model, strict=strict, reset_optimizer=reset_optimizer)


# --------------------------------------------------------------------------
# VecNormalize
# --------------------------------------------------------------------------


def _ports(result: Any) -> tuple[Any, Any]:
    plan = getattr(result, "plan", result)
    if not (hasattr(plan, "old") and hasattr(plan, "new") and hasattr(plan.new, "inputs")):
        raise ConversionError(f"expected the Result (or Plan) of onnx_surgery.surgery, got {type(result).__name__}")
    return plan.old.inputs, plan.new.inputs


def remap_vecnormalize(old: Any, result: Any, new_env: Any) -> Any:
    """A VecNormalize around ``new_env`` holding ``old``'s observation statistics, remapped
    by the unit ids of the surgery ``result``.

    Shared features keep their running mean and variance, new features (and new Dict keys)
    start at mean 0 and variance 1, so that a zero input stays zero after normalisation,
    removed ones are dropped.  The reward statistics and settings are kept as they are;
    the observation count stays the old one (it weighs the old statistics when they update).
    ``old`` is never modified.

    Args:
        old: a path to a saved VecNormalize or the object. A path is unpickled, which runs the
            code it holds: pass only your own files, never untrusted input (docs/THREAT_MODEL.md).
        result: the surgery's ``Result`` (or its ``Plan``).
        new_env: the new agent's VecEnv (e.g. a DummyVecEnv).

    Returns:
        A new VecNormalize around ``new_env``.

    Raises:
        ConversionError: ``old`` is not a VecNormalize, or ``new_env`` not a VecEnv.

    Examples:
        >>> new.set_env(cs.remap_vecnormalize("vecnormalize.pkl", result, new_env))
    """
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

    if isinstance(old, VecNormalize):
        src = old
    else:
        try:
            with open(old, "rb") as fh:  # a pickle: a file the user trusts, as for SB3's own load
                src = pickle.load(fh)  # what VecNormalize.load does, without its shape check
        except (OSError, pickle.UnpicklingError, EOFError, TypeError) as exc:
            raise ConversionError(f"cannot read a saved VecNormalize from {old!r}: {exc}") from None
        if not isinstance(src, VecNormalize):
            raise ConversionError(f"{old!r} holds a {type(src).__name__}, not a VecNormalize")
    if not isinstance(new_env, VecEnv):
        raise ConversionError(f"new_env must be a VecEnv (e.g. DummyVecEnv), got {type(new_env).__name__}")
    old_ports, new_ports = _ports(result)
    out = VecNormalize(
        new_env,
        training=src.training,
        norm_obs=src.norm_obs,
        norm_reward=src.norm_reward,
        clip_obs=src.clip_obs,
        clip_reward=src.clip_reward,
        gamma=src.gamma,
        epsilon=src.epsilon,
        norm_obs_keys=_new_norm_keys(src, new_env),
    )
    out.ret_rms = copy.deepcopy(src.ret_rms)
    if not src.norm_obs:
        return out
    old_stats = src.obs_rms if isinstance(src.obs_rms, dict) else {None: src.obs_rms}
    new_stats = out.obs_rms if isinstance(out.obs_rms, dict) else {None: out.obs_rms}
    for key, rms in new_stats.items():
        name = "obs" if key is None else f"obs.{key}"
        port = new_ports.get(name)
        old_rms = old_stats.get(key)
        fresh = RunningMeanStd(shape=rms.mean.shape)  # mean 0, var 1
        if old_rms is None or port is None or port.canonical not in old_ports:
            new_stats[key] = fresh
            continue
        old_port = old_ports[port.canonical]
        axis = port.axis - 1  # the statistics have no batch axis
        mean, var = fresh.mean.copy(), fresh.var.copy()
        old_pos = {u: i for i, u in enumerate(old_port.units)}
        for j, u in enumerate(port.units):
            if u in old_pos:
                i = old_pos[u]
                _put(mean, axis, j, _take(old_rms.mean, old_port.axis - 1, i))
                _put(var, axis, j, _take(old_rms.var, old_port.axis - 1, i))
        fresh.mean, fresh.var, fresh.count = mean, var, old_rms.count
        new_stats[key] = fresh
    out.obs_rms = new_stats if isinstance(out.obs_rms, dict) else new_stats[None]
    return out


def _take(a: np.ndarray, axis: int, i: int) -> np.ndarray:
    return np.take(a, i, axis=axis)


def _put(a: np.ndarray, axis: int, j: int, value: np.ndarray) -> None:
    index: list[Any] = [slice(None)] * a.ndim
    index[axis] = j
    a[tuple(index)] = value


def _new_norm_keys(src: Any, new_env: Any) -> list[str] | None:
    import gymnasium as gym

    space = new_env.observation_space
    if not isinstance(space, gym.spaces.Dict) or not src.norm_obs:
        return None
    old_keys = set(src.norm_obs_keys or [])
    old_all = set(getattr(src.observation_space, "spaces", {}))
    # keys normalised before stay so; a new key is normalised (with identity statistics)
    return [k for k in space.spaces if k in old_keys or k not in old_all]
