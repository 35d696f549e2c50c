"""A torch optimiser's state carried through a surgery, and the unit matching it rests on.

Shared by the converters that continue training after a surgery (``converters.sb3_continue``,
``converters.rllib_continue``): the state of each old parameter (Adam's ``exp_avg``,
``exp_avg_sq`` and ``step``) is moved by the surgery's plan through both torch parameter maps, so
that positions whose units survived keep their old moments and new positions start at zero; a
parameter with no source (a new layer) starts fresh.  The state is keyed by parameter name, so
that it can cross a process boundary (an RLlib learner on another node).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import onnx
import torch

from . import ConversionError
from . import _common as C


def port_units(plan: Any, kind: str, name: str | None = None) -> tuple[list[str] | None, list[str] | None]:
    """The unit ids of a port the surgery paired, in the old and the new model.

    Args:
        plan: the surgery's plan (``Result.plan``).
        kind: ``"input"`` or ``"output"``.
        name: the port's name in the new model; None for the first paired port of that kind.

    Returns:
        (old unit ids, new unit ids), or (None, None) when no such port was paired.

    Examples:
        >>> port_units(result.plan, "output", "action_mean")
        (['0', '1'], ['0', '1', '2'])
    """
    for p in plan.ports:
        if p.kind == kind and p.status == "paired" and (name is None or p.name == name):
            side_new = plan.new.inputs if kind == "input" else plan.new.outputs
            side_old = plan.old.inputs if kind == "input" else plan.old.outputs
            return side_old[p.old_name].units, side_new[p.name].units
    return None, None


def unit_index(
    old_units: Sequence[str] | None, new_units: Sequence[str] | None, n_old: int, n_new: int, what: str
) -> np.ndarray:
    """For each new position, the old one with the same unit id, or -1.

    Args:
        old_units: the old unit ids, or None (positions then match one to one).
        new_units: the new unit ids, or None.
        n_old: the old number of positions.
        n_new: the new number of positions.
        what: what the positions are, for the message.

    Returns:
        An int64 array of length ``n_new``.

    Raises:
        ConversionError: the size changed and there are no unit ids to match by.

    Examples:
        >>> unit_index(["a", "b"], ["b", "c", "a"], 2, 3, "action space")
        array([ 1, -1,  0])
    """
    if old_units is None or new_units is None:
        if n_old != n_new:
            raise ConversionError(
                f"continue_from: the {what} changed size ({n_old} -> {n_new}) and the "
                "surgery paired no port with unit ids to match them by"
            )
        return np.arange(n_new)
    where = {u: i for i, u in enumerate(old_units)}
    return np.array([where.get(u, -1) for u in new_units], dtype=np.int64)


def remap_state(
    old_state: Mapping[str, Mapping[str, Any]],
    new_params: Mapping[str, torch.Tensor],
    plan: Any,
    new_model: onnx.ModelProto,
) -> tuple[dict[str, dict[str, Any]], list[str], list[str]]:
    """The optimiser state of the new parameters, moved from the old ones through the plan.

    Args:
        old_state: old parameter name -> its optimiser state (``exp_avg``, ``exp_avg_sq``, ``step``).
        new_params: the new optimiser's parameters by name (their shape, dtype and device).
        plan: the surgery's plan (``Result.plan``).
        new_model: the surgery's new model (its torch parameter map names the new parameters).

    Returns:
        (new parameter name -> state, the names carried, the names that start fresh).

    Examples:
        >>> states, carried, fresh = remap_state(old_state, dict(net.named_parameters()), result.plan, result.model)
    """
    from onnx_surgery.remap import sources

    old_entries = C.read_param_map(plan.old.model, "torch")
    new_entries = C.read_param_map(new_model, "torch")
    by_init: dict[str, list] = {}
    for e in old_entries:
        if e.get("initializer"):
            by_init.setdefault(e["initializer"], []).append(e)
    srcs = sources(plan)
    states: dict[str, dict[str, Any]] = {}
    carried, fresh = [], []
    for e in new_entries:
        name, init = e["param"], e.get("initializer")
        p = new_params.get(name)
        if p is None:  # not this optimiser's (SAC: actor / critic), or a buffer
            continue
        src = srcs.get(init) if init else None
        if src is None or not src.old_tensor or src.old_tensor not in by_init:
            fresh.append(name)
            continue
        olds = [o for o in by_init[src.old_tensor] if o["param"] in old_state]
        if not olds:
            fresh.append(name)
            continue
        old_init = plan.old.gi.array(src.old_tensor)
        state: dict = {}
        keys = set.intersection(*(set(old_state[o["param"]]) for o in olds))
        for k in keys:
            vals = [old_state[o["param"]][k] for o in olds]
            if not all(torch.is_tensor(v) and v.dim() > 0 for v in vals):  # step: a scalar
                state[k] = vals[0].clone() if torch.is_tensor(vals[0]) else vals[0]
                continue
            arr = np.zeros(old_init.shape, dtype=np.float32)
            for o, v in zip(olds, vals):
                arr = C.to_onnx(o, v.detach().cpu().numpy(), arr)
            moved = C.from_onnx(e, src.remap(arr))
            state[k] = torch.as_tensor(np.array(moved, dtype=np.float32)).to(p.device, p.dtype).reshape(p.shape)
        states[name] = state
        carried.append(name)
    return states, carried, fresh


def carry(
    old_opt: torch.optim.Optimizer,
    new_opt: torch.optim.Optimizer,
    old_mod: torch.nn.Module,
    new_mod: torch.nn.Module,
    plan: Any,
    new_model: onnx.ModelProto,
) -> dict[str, list[str]]:
    """Carry ``old_opt``'s state into ``new_opt``, both live in this process (``remap_state``).

    Args:
        old_opt: the old agent's optimiser.
        new_opt: the new agent's optimiser.
        old_mod: the old exported module (its parameter names are the old parameter map's).
        new_mod: the new exported module.
        plan: the surgery's plan (``Result.plan``).
        new_model: the surgery's new model.

    Returns:
        ``{"carried": [...], "fresh": [...]}``: the new parameter names.

    Examples:
        >>> carry(old.policy.optimizer, new.policy.optimizer, old_net, new_net, result.plan, result.model)
        {'carried': ['q_net.0.weight', ...], 'fresh': []}
    """
    old_names = {id(p): n for n, p in old_mod.named_parameters()}
    old_state = {old_names[id(p)]: s for p, s in old_opt.state.items() if id(p) in old_names}
    in_opt = {id(p) for g in new_opt.param_groups for p in g["params"]}
    new_params = {n: p for n, p in new_mod.named_parameters() if id(p) in in_opt}
    states, carried, fresh = remap_state(old_state, new_params, plan, new_model)
    for name, state in states.items():
        new_opt.state[new_params[name]] = state
    return {"carried": carried, "fresh": fresh}
