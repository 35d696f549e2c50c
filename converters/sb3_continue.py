"""Continuing to train after a surgery: carry the old SB3 agent's training state into the new one.

``converters.sb3.load_weights(new_algo, result, continue_from=old_algo, ...)`` loads the surgery's
weights, then carries, each part switchable:

``optimizer``
    the optimiser state (Adam's ``exp_avg``/``exp_avg_sq`` and ``step``), remapped by the surgery's plan
    through both torch parameter maps: positions whose units survived keep the old moments, new
    positions start at zero; a parameter with no source (a new layer) starts fresh.
``exploration``
    DQN: no restart of the exploration schedule: it starts at the old agent's current rate and goes on
    to the new agent's final rate over the new agent's exploration fraction.
``counters``
    ``num_timesteps``, ``_n_updates``, ``_n_calls``, ``_episode_num`` (they survive ``learn`` only with
    ``reset_num_timesteps=False``).
``replay_buffer``
    off-policy agents: the old transitions in the new spaces, oldest first; observation features the
    new agent has and the old one had not are zero (what ``preserve`` assumes), a transition whose
    action the new agent lacks is dropped. The new agent's ``learning_starts`` is lowered by the
    number of transitions carried (the buffer is not empty, so learning need not wait for it to fill).

Needs the surgery's Result (``onnx_surgery.surgery(...)``: it holds the plan); the spaces are matched
by the unit ids of the ONNX ports (``obs`` and the action output)."""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from . import ConversionError
from . import _common as C

# The recipe the study in experiments/ chose (experiments/RESULTS.md, "Continuing to train"): on the
# tuning seeds, every candidate that carried the replay buffer (and so trained from step 0 on it) or
# skipped the exploration restart did worse than carrying nothing, so by default nothing is carried:
# the new agent restarts its exploration on an empty buffer, as after a plain load_weights.
RECIPE = {"optimizer": False, "exploration": False, "counters": False, "replay_buffer": False}
# ... and the surgery it was measured with: onnx_surgery.surgery(old, new, **RECIPE_SURGERY) (the
# paper's keep: the new inputs' and units' own initialisation, not preserve's zeros).
RECIPE_SURGERY = {"init": "keep", "perturb": None}
PARTS = tuple(RECIPE)


def load_continuing(algo: Any, result: Any, old_algo: Any, *, strict: bool = True, **parts: Any) -> dict:
    """Load ``result`` into ``algo`` and carry the parts of ``old_algo``'s state (see the module
    doc); unspecified parts follow RECIPE.  Returns what was carried, part by part."""
    from . import sb3

    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ConversionError(f"continue_from: unknown part(s) {unknown}; the parts are {list(PARTS)}")
    plan = getattr(result, "plan", None)
    if plan is None:
        raise ConversionError("continue_from needs the surgery's Result (onnx_surgery.surgery(...)), "
                              "not a file: the plan says where each old position went")
    if type(old_algo) is not type(algo):
        raise ConversionError(f"continue_from: the old agent is a {type(old_algo).__name__}, "
                              f"the new one a {type(algo).__name__}")
    want = dict(RECIPE, **{k: bool(v) for k, v in parts.items()})
    model = result.model
    loaded = sb3.load_weights(algo, model, strict=strict, reset_optimizer=True)
    done: dict[str, Any] = {"loaded": list(loaded)}
    if want["optimizer"]:
        done["optimizer"] = _carry_optimizer(algo, old_algo, plan, model)
    if want["exploration"] and hasattr(algo, "exploration_schedule"):
        done["exploration"] = _carry_exploration(algo, old_algo)
    if want["counters"]:
        for name in ("num_timesteps", "_n_updates", "_n_calls", "_episode_num"):
            if hasattr(old_algo, name):
                setattr(algo, name, getattr(old_algo, name))
        done["counters"] = {"num_timesteps": algo.num_timesteps, "_n_updates": getattr(algo, "_n_updates", 0)}
    if want["replay_buffer"] and getattr(old_algo, "replay_buffer", None) is not None:
        done["replay_buffer"] = _carry_buffer(algo, old_algo, plan)
    return done


# ---------------------------------------------------------------- optimiser


def _named(module: torch.nn.Module) -> dict[int, str]:
    return {id(p): n for n, p in module.named_parameters()}


def _carry_optimizer(algo, old_algo, plan, new_model) -> dict:
    from . import sb3

    kind = sb3._kind(algo)
    old_mod, new_mod = sb3._spec(old_algo, kind).module, sb3._spec(algo, kind).module
    holders = list(zip(sb3.optimizer_holders(old_algo), sb3.optimizer_holders(algo)))
    if not holders:
        return {"carried": [], "fresh": []}
    out: dict = {"carried": [], "fresh": []}
    for old_h, new_h in holders:
        part = _carry_one(old_h.optimizer, new_h.optimizer, old_mod, new_mod, plan, new_model)
        out["carried"] += part["carried"]
        out["fresh"] += part["fresh"]
    return out


def _carry_one(old_opt, new_opt, old_mod, new_mod, plan, new_model) -> dict:
    from onnx_surgery.remap import sources

    if type(old_opt) is not type(new_opt):
        raise ConversionError(f"continue_from: optimiser {type(old_opt).__name__} in the old agent, "
                              f"{type(new_opt).__name__} in the new one")
    in_opt = {id(p) for g in new_opt.param_groups for p in g["params"]}
    old_entries = C.read_param_map(plan.old.model, "torch")
    new_entries = C.read_param_map(new_model, "torch")
    old_names = _named(old_mod)
    old_state = {old_names[id(p)]: s for p, s in old_opt.state.items() if id(p) in old_names}
    by_init: dict[str, list] = {}
    for e in old_entries:
        if e.get("initializer"):
            by_init.setdefault(e["initializer"], []).append(e)
    srcs = sources(plan)
    new_params = dict(new_mod.named_parameters())
    carried, fresh = [], []
    for e in new_entries:
        name, init = e["param"], e.get("initializer")
        p = new_params.get(name)
        if p is not None and id(p) not in in_opt:   # another optimiser's (SAC: actor / critic)
            continue
        src = srcs.get(init) if init else None
        if p is None or src is None or not src.old_tensor or src.old_tensor not in by_init:
            if p is not None:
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
        new_opt.state[p] = state
        carried.append(name)
    return {"carried": carried, "fresh": fresh}


# ---------------------------------------------------------------- exploration


def _carry_exploration(algo, old_algo) -> dict:
    try:
        from stable_baselines3.common.utils import LinearSchedule

        def linear(a, b, f):
            return LinearSchedule(a, b, f)
    except ImportError:  # SB3 < 2.6
        from stable_baselines3.common.utils import get_linear_fn as linear
    start = float(old_algo.exploration_rate)
    algo.exploration_initial_eps = start
    algo.exploration_schedule = linear(start, algo.exploration_final_eps, algo.exploration_fraction)
    algo.exploration_rate = start
    return {"start": start, "final": float(algo.exploration_final_eps)}


# ---------------------------------------------------------------- replay buffer


def _port_units(plan, kind: str, name: str | None = None):
    """(old unit ids, new unit ids) of the first input (kind "input") or of output `name`."""
    for p in plan.ports:
        if p.kind == kind and p.status == "paired" and (name is None or p.name == name):
            side_new = plan.new.inputs if kind == "input" else plan.new.outputs
            side_old = plan.old.inputs if kind == "input" else plan.old.outputs
            return side_old[p.old_name].units, side_new[p.name].units
    return None, None


def _index(old_units, new_units, n_old: int, n_new: int, what: str) -> np.ndarray:
    """For each new position, the old one with the same unit id, or -1."""
    if old_units is None or new_units is None:
        if n_old != n_new:
            raise ConversionError(f"continue_from: the {what} changed size ({n_old} -> {n_new}) and the "
                                  "surgery's ports carry no unit ids to match them")
        return np.arange(n_new)
    where = {u: i for i, u in enumerate(old_units)}
    return np.array([where.get(u, -1) for u in new_units], dtype=np.int64)


def _carry_buffer(algo, old_algo, plan) -> dict:
    import gymnasium as gym

    old_b, new_b = old_algo.replay_buffer, algo.replay_buffer
    if new_b is None:
        raise ConversionError("continue_from: the new agent has no replay buffer")
    if not isinstance(new_b.observation_space, gym.spaces.Box) or len(new_b.obs_shape) != 1:
        raise ConversionError("continue_from: the replay buffer can be carried for 1-D Box observations only")
    if getattr(old_b, "optimize_memory_usage", False) or getattr(new_b, "optimize_memory_usage", False):
        raise ConversionError("continue_from: replay buffers with optimize_memory_usage are not supported")
    n = old_b.buffer_size if old_b.full else old_b.pos
    order = np.concatenate([np.arange(old_b.pos, old_b.buffer_size), np.arange(old_b.pos)]) if old_b.full \
        else np.arange(n)
    flat = lambda a: a[order].reshape(n * old_b.n_envs, *a.shape[2:])  # noqa: E731  oldest first
    obs, nxt = flat(old_b.observations), flat(old_b.next_observations)
    act, rew, done = flat(old_b.actions), flat(old_b.rewards), flat(old_b.dones)
    tout = flat(old_b.timeouts) if getattr(old_b, "timeouts", None) is not None else np.zeros_like(done)
    o_old, o_new = _port_units(plan, "input")
    obs_idx = _index(o_old, o_new, obs.shape[-1], new_b.obs_shape[0], "observation")
    keep = np.ones(len(act), dtype=bool)
    if isinstance(new_b.action_space, gym.spaces.Discrete):
        a_old, a_new = _port_units(plan, "output", _action_port(plan))
        a_idx = _index(a_old, a_new, int(old_b.action_space.n), int(new_b.action_space.n), "action space")
        to_new = np.full(int(old_b.action_space.n), -1, dtype=np.int64)
        to_new[a_idx[a_idx >= 0]] = np.flatnonzero(a_idx >= 0)
        a = act.reshape(-1).astype(np.int64)
        mapped = to_new[a]
        keep &= mapped >= 0
        act = mapped.reshape(act.shape).astype(new_b.actions.dtype)
    elif act.shape[1:] != new_b.actions.shape[2:]:
        raise ConversionError("continue_from: a changed Box action space cannot be carried in the buffer")

    def map_obs(x):
        out = np.zeros((len(x), new_b.obs_shape[0]), dtype=new_b.observations.dtype)
        sel = obs_idx >= 0
        out[:, sel] = x[:, obs_idx[sel]]
        return out
    obs, nxt, act, rew, done, tout = map_obs(obs[keep]), map_obs(nxt[keep]), act[keep], rew[keep], done[keep], tout[keep]
    k = new_b.n_envs
    rows = min(len(obs) // k, new_b.buffer_size)
    take = slice(len(obs) - rows * k, len(obs))   # the most recent that fill whole rows
    shape = lambda a: a[take].reshape(rows, k, *a.shape[1:])  # noqa: E731
    new_b.observations[:rows] = shape(obs)
    new_b.next_observations[:rows] = shape(nxt)
    new_b.actions[:rows] = shape(act).reshape(rows, k, *new_b.actions.shape[2:])
    new_b.rewards[:rows] = shape(rew)
    new_b.dones[:rows] = shape(done)
    if getattr(new_b, "timeouts", None) is not None:
        new_b.timeouts[:rows] = shape(tout)
    new_b.pos = rows % new_b.buffer_size
    new_b.full = rows == new_b.buffer_size
    carried = rows * k
    if hasattr(algo, "learning_starts"):
        algo.learning_starts = max(0, int(algo.learning_starts) - carried)
    return {"transitions": carried, "dropped_actions": int((~keep).sum()), "old": int(n * old_b.n_envs),
            "learning_starts": int(getattr(algo, "learning_starts", 0))}


def _action_port(plan) -> str | None:
    names = [o for o in plan.new.outputs]
    for n in ("q", "action_logits", "action_mean"):
        if n in names:
            return n
    return names[0] if names else None
