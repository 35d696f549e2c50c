"""RLlib (Ray) RLModules <-> annotated ONNX (through ``converters.torch``): a surgery on an agent
trained on a cluster, which then trains on.

RLlib's new API stack keeps a module's state apart from its architecture: the new ``Algorithm`` is
built from a changed config (a new observation space, wider ``fcnet_hiddens``), and the surgery's
weights go into its learners' state (``LearnerGroup.set_state``), from which every env runner is
synced.

``export(algo_or_module, path, *, module_id=None, obs_units=None, action_units=None)``
    An ``Algorithm`` (its learner's module: the full one, with the value function), a
    ``MultiRLModule`` (one module per call: ``module_id=``, which may be left out when it holds one)
    or a torch ``RLModule`` to an annotated ONNX model.  Graphs (``rllib_modules.SUPPORTED``):

    - PPO, APPO, IMPALA (``DefaultPPOTorchRLModule``): input ``obs``; outputs
      ``action_dist_inputs`` (the logits of a Discrete action, or a Box action's means then
      log-stds) and ``value`` [B, 1] (``compute_values`` squeezes it to [B]);
    - DQN (``DefaultDQNTorchRLModule``): input ``obs``; output ``q`` [B, actions], or with dueling
      (the default) ``advantages`` [B, actions] and ``state_value`` [B, 1], the Q-values being
      ``advantages - advantages.mean(-1) + state_value``;
    - SAC (``DefaultSACTorchRLModule``, Box actions): inputs ``obs`` and ``actions``; outputs
      ``action_dist_inputs``, ``q`` and ``q_twin`` [B, 1] (with ``twin_q``).

    Encoders: the default MLP and CNN ones (an image observation is [B, H, W, C], its unit axis
    the channels, 3), and PPO's LSTM one (``use_lstm``): the graph runs a sequence from a given
    state, inputs ``obs`` [B, T, F] (unit axis 2) and ``state_in.actor.h``, ``state_in.actor.c``,
    ``state_in.critic.h``, ``state_in.critic.c`` [B, layers, cells] (``state_in.h``, ``.c`` with
    ``vf_share_layers``), outputs [B, T, ...] and ``state_out.*``.  Unit ids default from the
    spaces: positional along the observation's unit axis; a Discrete(n) action "0".."n-1"; a Box
    action's ``"<a>:mean"``, ``"<a>:log_std"``.
    Layer ids are the module's attribute paths with each ``nn.Sequential`` position named by role
    (``converters.roles``): ``encoder.actor_encoder.net.mlp.hidden0``, ``pi.net.mlp.out``,
    ``vf.net.mlp.out``, ``encoder.net.mlp.hidden0`` and ``af.net.mlp.out`` (DQN),
    ``pi_encoder.net.mlp.hidden0`` and ``qf.net.mlp.out`` (SAC).
``load_weights(algo_or_module, result, *, module_id=None, continue_from=None, strict=True)``
    A surgery's result (a path, an ``onnx.ModelProto`` or the ``onnx_surgery.Result``) into a new
    ``Algorithm`` (its learners, then every env runner, local and remote, and the evaluation env
    runners) or a bare RLModule; target networks become copies of the loaded networks, and the
    learners' optimisers start fresh (the moments they held belong to other weights).  With
    ``continue_from=old_algo`` (needs the ``Result``: the plan says where each old position went)
    the old learner's optimiser state is carried too (``converters.rllib_continue``).

Not supported, each a one-line ConversionError saying what is: the old API stack (``Policy``,
``ModelV2``), TensorFlow modules, stateful modules other than PPO's LSTM, distributional DQN,
other RLModule classes, a module the exporter cannot trace.
Observation filters (``MeanStdFilter``) and other connectors run outside the module and are not
part of the graph.
"""

from __future__ import annotations

import json
import re
import warnings
from collections.abc import Sequence
from typing import Any

import onnx
import torch

from onnx_surgery import contract

from . import ConversionError, roles
from . import _common as C
from . import rllib_modules as M
from . import torch as ct
from .rllib_continue import load_continuing
from .rllib_modules import HELP, SUPPORTED, example_inputs, module_spec, obs_axis
from .rllib_state import is_algorithm, learner_module, load_into, module_state, push, resolve

__all__ = ["export", "load_weights", "module_state", "SUPPORTED", "ConversionError"]

# a head (pi, vf, af, qf, ...) ends in its output layer; an encoder's stacks are all hidden layers
_ENCODER = re.compile(r"(^|\.|_)encoders?(\.|$)")


# --------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------


def _roles(net: torch.nn.Module) -> dict[str, str]:
    return roles.role_names(net, lambda name: not _ENCODER.search(name))


def export(
    algo_or_module: Any,
    path: Any = None,
    *,
    module_id: str | None = None,
    obs_units: Sequence[Any] | None = None,
    action_units: Sequence[Any] | None = None,
    dynamo: bool = True,
) -> onnx.ModelProto:
    """Export an RLlib Algorithm's or RLModule's networks to an annotated ONNX model (module doc).

    Args:
        algo_or_module: an Algorithm (new API stack; its learner's module), a MultiRLModule or a
            torch RLModule.
        path: where to save the model; None to only return it.
        module_id: the module's id in an Algorithm or a MultiRLModule; None when it holds one.
        obs_units: one unit id per observation feature (an image's channels); None for positions.
        action_units: one unit id per action (Discrete) or action dimension (Box).
        dynamo: the torch exporter (``converters.torch.export``).

    Returns:
        The annotated model.

    Raises:
        ConversionError: one line saying what is supported, for what cannot be exported.

    Examples:
        >>> export(algo, "old.onnx", obs_units=["cart_velocity", "pole_angle"])
        >>> [o.name for o in export(algo).graph.output]
        ['action_dist_inputs', 'value']
    """
    C.check_flag(dynamo, "dynamo=")
    if obs_units is not None:
        C.check_ids(obs_units, "obs_units=")
    if action_units is not None:
        C.check_ids(action_units, "action_units=")
    _, module = resolve(algo_or_module, module_id)
    spec = module_spec(module)
    axis = obs_axis(module)
    width = int(module.observation_space.shape[-1])  # features, or an image's channels
    obs = [str(u) for u in obs_units] if obs_units is not None else [str(i) for i in range(width)]
    if len(obs) != width:
        raise ConversionError(f"{len(obs)} obs_units given for an observation of {width} along axis {axis}")
    units = {"obs": obs, **M.action_units(module, spec, action_units)}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = ct.export(
                spec.net,
                example_inputs(module, spec),
                None,
                units=units,
                input_names=spec.input_names,
                output_names=spec.output_names,
                dynamo=dynamo,
                dynamic_axes={"obs": {1: "time"}} if spec.recurrent else None,
            )
        except ConversionError as exc:
            line = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))  # the exporters colour their messages
            raise ConversionError(f"{type(module).__name__}: {line} ({HELP})") from None
    _drop_constants(model)
    for w in caught:  # the exporter's own notes, but not the constants dropped above
        if "no initializer holds" not in str(w.message):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    roles.relabel(model, _roles(spec.net))
    C.set_meta(model.metadata_props, contract.axis_key("obs"), str(axis))
    if path is not None:
        C.save_model(model, path)
    return model


def _drop_constants(model: onnx.ModelProto) -> None:
    """Drop from the parameter map the buffers no node reads (the log-std clip constant of every
    RLlib head): configuration, not weights; a parameter the graph lacks stays, and is refused."""
    entries = C.read_param_map(model, "torch")
    kept = [e for e in entries if e.get("initializer") is not None or e.get("kind") != "buffer"]
    missing = [e["param"] for e in kept if e.get("initializer") is None]
    if missing:
        raise ConversionError(f"no initializer of the exported graph holds the parameters {missing}; {HELP}")
    C.write_param_map(model, "torch", kept, exporter=_exporter(model))


def _exporter(model: onnx.ModelProto) -> str:
    raw = C.get_meta(model.metadata_props, contract.PARAM_MAP_KEY)
    return str(json.loads(raw or "{}").get("exporter", "dynamo"))


# --------------------------------------------------------------------------
# load back
# --------------------------------------------------------------------------


def load_weights(
    algo_or_module: Any,
    result: Any,
    *,
    module_id: str | None = None,
    continue_from: Any = None,
    strict: bool = True,
) -> Any:
    """Load a surgery's result into an Algorithm (learners and env runners) or an RLModule.

    Args:
        algo_or_module: the new Algorithm, MultiRLModule or RLModule.
        result: a path, an ``onnx.ModelProto`` or the ``Result`` of ``onnx_surgery.surgery``.
        module_id: the module's id in an Algorithm or a MultiRLModule; None when it holds one.
        continue_from: the old Algorithm, to carry its learner's optimiser state too
            (``converters.rllib_continue``; needs the ``Result``).
        strict: refuse a parameter the module lacks or the map lacks.

    Returns:
        The parameter names loaded; with ``continue_from``, ``{"loaded": [...], "optimizer":
        {"carried": [...], "fresh": [...]}}``.

    Raises:
        ConversionError: the architectures differ, or what ``continue_from`` needs is missing.

    Examples:
        >>> result = onnx_surgery.surgery("old.onnx", "new.onnx")
        >>> load_weights(new_algo, result, continue_from=old_algo)["optimizer"]["fresh"]
        []
    """
    C.check_flag(strict, "strict=")
    if continue_from is not None:
        return load_continuing(algo_or_module, result, continue_from, module_id=module_id, strict=strict)
    model = C.load_model(result)
    if not is_algorithm(algo_or_module):
        return load_into(resolve(algo_or_module, module_id)[1], model, strict=strict)
    module_id, module = learner_module(algo_or_module, module_id)
    loaded = load_into(module, model, strict=strict)
    push(algo_or_module, module_id, module)
    return loaded
