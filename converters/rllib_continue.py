"""Continuing to train an RLlib agent after a surgery: the old learner's optimiser state, remapped.

``converters.rllib.load_weights(new_algo, result, continue_from=old_algo)`` loads the surgery's
weights (``converters.rllib``), then carries each optimiser's state (Adam's ``exp_avg``,
``exp_avg_sq`` and ``step``) from the old algorithm's learner to the new one's, optimiser by
optimiser (by name: PPO's ``default_optimizer``; SAC's ``policy``, ``qf``, ``alpha``), remapped by the
surgery's plan as ``converters.sb3_continue`` does (``converters.optimizer_state``): positions
whose units survived keep their old moments, new positions start at zero, a parameter with no
source (a new layer) starts fresh.  The states travel by parameter name through
``LearnerGroup.foreach_learner``, so remote learners (``num_learners > 0``) get them too; every
learner of a group holds the same state, so the old one is read from its first learner.

Needs the surgery's ``Result`` (it holds the plan) and two Algorithms of the same class.
"""

from __future__ import annotations

from typing import Any

from . import ConversionError
from . import optimizer_state as O
from .rllib_state import is_algorithm, learner_module, load_into, optimizer_states, pick, push


def _first(results: Any) -> Any:
    return next(iter(results)).get()


def load_continuing(
    algo: Any, result: Any, old_algo: Any, *, module_id: str | None = None, strict: bool = True
) -> dict:
    """Load ``result`` into ``algo`` and carry ``old_algo``'s optimiser state (the module doc).

    Args:
        algo: the new Algorithm.
        result: the surgery's ``Result`` (it holds the plan).
        old_algo: the old Algorithm, of the same class.
        module_id: the module's id; None when the algorithm has one module.
        strict: refuse a parameter the module lacks or the map lacks.

    Returns:
        ``{"loaded": [...], "optimizer": {"carried": [...], "fresh": [...]}}``: parameter names.

    Raises:
        ConversionError: no plan, different algorithms or optimisers, different architectures.

    Examples:
        >>> load_continuing(new, result, old)["optimizer"]["fresh"]
        []
    """
    plan = getattr(result, "plan", None)
    if plan is None:
        raise ConversionError(
            "continue_from needs the surgery's Result (onnx_surgery.surgery(...)), "
            "not a file: the plan says where each old position went"
        )
    if not (is_algorithm(algo) and is_algorithm(old_algo)):
        raise ConversionError(
            f"continue_from carries a learner's optimiser state: both agents must be Algorithms, got "
            f"{type(algo).__name__} and {type(old_algo).__name__}"
        )
    if type(old_algo) is not type(algo):
        raise ConversionError(
            f"continue_from: the old agent is a {type(old_algo).__name__}, the new one a {type(algo).__name__}"
        )
    module_id, module = learner_module(algo, module_id)
    old_ids = list(old_algo.learner_group.get_ctor_args_and_kwargs()[1]["module_spec"].rl_module_specs)
    old_id = module_id if module_id in old_ids else pick(dict.fromkeys(old_ids), None)[0]
    old = _first(old_algo.learner_group.foreach_learner(optimizer_states, module_id=old_id))
    new = _first(algo.learner_group.foreach_learner(optimizer_states, module_id=module_id))
    for name, spec in new.items():  # every check before anything is loaded
        if name in old and old[name]["type"] != spec["type"]:
            raise ConversionError(
                f"continue_from: optimiser {name} is a {old[name]['type']} in the old agent, a {spec['type']} in the new one"
            )
    model = result.model
    loaded = load_into(module, model, strict=strict)
    states: dict[str, dict[str, dict[str, Any]]] = {}
    carried: list[str] = []
    fresh: list[str] = []
    for name, spec in new.items():
        if name not in old:
            fresh += list(spec["params"])
            continue
        states[name], c, f = O.remap_state(old[name]["state"], spec["params"], plan, model)
        carried += c
        fresh += f
    push(algo, module_id, module, states)
    return {"loaded": loaded, "optimizer": {"carried": carried, "fresh": fresh}}
