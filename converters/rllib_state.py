"""An RLlib Algorithm's learner module, read and written (``converters.rllib`` and ``rllib_continue``).

The env runners hold inference-only modules (no value function): the module a surgery reads and
writes is the learner's, copied here from the learner group's spec and state
(``LearnerGroup.get_state``), and written back through ``LearnerGroup.set_state``, from which every
env runner is synced: all works the same with remote learners and env runners.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import onnx
import torch

from . import ConversionError
from . import _common as C
from . import torch as ct
from .rllib_modules import HELP, module_spec, sync_targets

LEARNER_MODULES = "learner/rl_module"


def is_algorithm(obj: Any) -> bool:
    """Whether ``obj`` is an RLlib Algorithm.

    Args:
        obj: anything.

    Returns:
        True for an ``Algorithm`` (of any API stack).

    Examples:
        >>> is_algorithm(PPOConfig().environment("CartPole-v1").build_algo())
        True
    """
    from ray.rllib.algorithms.algorithm import Algorithm

    return isinstance(obj, Algorithm)


def check_new_stack(algo: Any) -> None:
    """Refuse an Algorithm on RLlib's old API stack.

    Args:
        algo: an Algorithm.

    Raises:
        ConversionError: one line saying what is supported.

    Examples:
        >>> check_new_stack(algo)
    """
    config = algo.config
    if not (config.enable_rl_module_and_learner and config.enable_env_runner_and_connector_v2):
        raise ConversionError(
            f"{type(algo).__name__} runs on RLlib's old API stack (Policy, ModelV2); {HELP} "
            "(config.api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True))"
        )


def pick(multi: Any, module_id: str | None) -> tuple[str, Any]:
    """One module of a MultiRLModule (or of anything with ``keys()`` and ``[]``).

    Args:
        multi: the MultiRLModule.
        module_id: the module's id; None when it holds one module.

    Returns:
        (module id, module).

    Raises:
        ConversionError: no such id, or several modules and no id.

    Examples:
        >>> pick(multi, "b")[0]
        'b'
    """
    ids = list(multi.keys())
    if module_id is None:
        if len(ids) != 1:
            raise ConversionError(f"the MultiRLModule holds the modules {ids}: pass module_id= (one ONNX model each)")
        module_id = ids[0]
    if module_id not in ids:
        raise ConversionError(f"module_id={module_id!r} is not a module of the MultiRLModule {ids}")
    return module_id, multi[module_id]


def learner_module(algo: Any, module_id: str | None = None) -> tuple[str, Any]:
    """A local copy of an Algorithm's learner module, with the learners' state.

    The env runners hold an inference-only copy (no value function): the copy is built from the
    learner group's module spec and its state read through ``LearnerGroup.get_state``, so the
    learners may be remote.

    Args:
        algo: an Algorithm on the new API stack.
        module_id: the module's id; None when the algorithm has one module.

    Returns:
        (module id, the torch RLModule).

    Examples:
        >>> learner_module(algo)[0]
        'default_policy'
    """
    check_new_stack(algo)
    group = algo.learner_group
    multi = group.get_ctor_args_and_kwargs()[1]["module_spec"].build()
    module_id, module = pick(multi, module_id)
    if hasattr(module, "make_target_networks"):  # the learner made its targets: the state holds them
        module.make_target_networks()
    module.set_state(group.get_state(components=f"{LEARNER_MODULES}/{module_id}")["learner"]["rl_module"][module_id])
    return module_id, module


def resolve(obj: Any, module_id: str | None = None) -> tuple[str | None, Any]:
    """The torch RLModule an Algorithm, a MultiRLModule or an RLModule stands for.

    Args:
        obj: an Algorithm (its learner's module), a MultiRLModule or an RLModule.
        module_id: the module's id in an Algorithm or a MultiRLModule.

    Returns:
        (module id or None for a bare RLModule, the RLModule).

    Raises:
        ConversionError: an old API stack Policy or anything else.

    Examples:
        >>> resolve(algo)[0]
        'default_policy'
    """
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
    from ray.rllib.core.rl_module.rl_module import RLModule

    if is_algorithm(obj):
        return learner_module(obj, module_id)
    if isinstance(obj, MultiRLModule):
        return pick(obj, module_id)
    if isinstance(obj, RLModule):
        return None, obj
    try:
        from ray.rllib.policy.policy import Policy
    except ImportError:  # pragma: no cover - a Ray without the old stack
        Policy = ()  # noqa: N806
    if isinstance(obj, Policy):
        raise ConversionError(f"{type(obj).__name__} is an old API stack Policy; {HELP}")
    raise ConversionError(f"expected an RLlib Algorithm, MultiRLModule or RLModule, got {type(obj).__name__}; {HELP}")


def load_into(module: Any, model: onnx.ModelProto, *, strict: bool = True) -> list[str]:
    """Load an exported graph's weights into a torch RLModule, all or nothing; its targets follow.

    Args:
        module: the RLModule (the new agent's).
        model: the ONNX model (a surgery's result, exported by ``converters.rllib.export``).
        strict: refuse a parameter the module lacks or the map lacks.

    Returns:
        The parameter names loaded.

    Raises:
        ConversionError: the architectures differ (names or shapes).

    Examples:
        >>> load_into(module, result.model)
        ['encoder.actor_encoder.net.mlp.0.weight', ...]
    """
    net = module_spec(module).net
    entries = C.read_param_map(model, "torch")
    mapped = {e["param"] for e in entries}
    params = {n for n, _ in net.named_parameters()}
    state = set(net.state_dict())
    if strict:
        extra = sorted(mapped - state)
        if extra:
            raise ConversionError(
                f"parameter {extra[0]} of the ONNX parameter map does not exist in the {type(module).__name__} "
                f"(different architecture?)"
            )
        lacking = sorted(params - mapped)
        if lacking:
            raise ConversionError(
                f"parameter {lacking[0]} of the {type(module).__name__} has no entry in the ONNX parameter map "
                f"(different architecture?)"
            )
    loaded = ct.load_weights(net, model, strict=False)
    sync_targets(module)
    return loaded


def push(algo: Any, module_id: str, module: Any, optimizer: dict[str, dict[str, dict[str, Any]]] | None = None) -> None:
    """The local module's state into every learner, then every env runner and evaluation one.

    Args:
        algo: the Algorithm.
        module_id: the module's id.
        module: the local copy of the learner module (``learner_module``), loaded.
        optimizer: the optimiser states to put in place (``set_optimizer_states``); None: the
            optimisers start fresh.

    Examples:
        >>> push(algo, "default_policy", module)
    """
    state = {name: value.detach().cpu().numpy() for name, value in module.state_dict().items()}
    algo.learner_group.set_state({"learner": {"rl_module": {module_id: state}}})
    algo.learner_group.foreach_learner(set_optimizer_states, module_id=module_id, states=optimizer or {})
    for group in (algo.env_runner_group, getattr(algo, "eval_env_runner_group", None)):
        if group is not None:
            group.sync_weights(
                from_worker_or_learner_group=algo.learner_group, inference_only=True, timeout_seconds=None
            )


def optimizer_states(learner: Any, module_id: str) -> dict[str, dict[str, Any]]:
    """Run in a learner (``LearnerGroup.foreach_learner``): the optimisers of a module.

    Args:
        learner: the Learner.
        module_id: the module's id.

    Returns:
        Optimiser name -> {"type": class name, "params": name -> an empty tensor of the
        parameter's shape and dtype, "state": name -> its state, on the CPU}.

    Examples:
        >>> next(iter(algo.learner_group.foreach_learner(optimizer_states, module_id="default_policy"))).get()
        {'default_optimizer': {'type': 'Adam', 'params': {...}, 'state': {...}}}
    """
    module = learner.module[module_id]
    names = {id(p): n for n, p in module.named_parameters()}
    out: dict[str, dict[str, Any]] = {}
    for opt_name, opt in learner.get_optimizers_for_module(module_id):
        params = [p for g in opt.param_groups for p in g["params"] if id(p) in names]
        out[opt_name] = {
            "type": type(opt).__name__,
            "params": {names[id(p)]: torch.empty(p.shape, dtype=p.dtype) for p in params},
            "state": {
                names[id(p)]: {k: v.detach().cpu().clone() if torch.is_tensor(v) else v for k, v in s.items()}
                for p, s in opt.state.items()
                if id(p) in names
            },
        }
    return out


def set_optimizer_states(learner: Any, module_id: str, states: dict[str, dict[str, dict[str, Any]]]) -> None:
    """Run in a learner: the optimisers of a module start fresh but for the states given.

    The moments an optimiser held before a load belong to other weights.  Adam's ``step`` stays a
    CPU scalar, the moments go to the parameter's device.

    Args:
        learner: the Learner.
        module_id: the module's id.
        states: optimiser name -> parameter name -> state.

    Examples:
        >>> algo.learner_group.foreach_learner(set_optimizer_states, module_id="default_policy", states={})
    """
    params = dict(learner.module[module_id].named_parameters())
    for opt_name, opt in learner.get_optimizers_for_module(module_id):
        opt.state.clear()
        for name, state in states.get(opt_name, {}).items():
            p = params[name]
            opt.state[p] = {k: v.to(p.device) if torch.is_tensor(v) and v.dim() > 0 else v for k, v in state.items()}


def module_state(algo_or_module: Any, module_id: str | None = None) -> dict[str, np.ndarray]:
    """The state dict of an Algorithm's learner module or of an RLModule, as numpy arrays.

    Args:
        algo_or_module: an Algorithm, a MultiRLModule or an RLModule.
        module_id: the module's id in an Algorithm or a MultiRLModule.

    Returns:
        Parameter and buffer name -> array.

    Examples:
        >>> sorted(module_state(algo))[:1]
        ['encoder.actor_encoder.net.mlp.0.bias']
    """
    _, module = resolve(algo_or_module, module_id)
    return {name: value.detach().cpu().numpy() for name, value in module.state_dict().items()}
