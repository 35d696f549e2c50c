"""Continuing to train after a surgery: carry the old SB3 agent's training state into the new one.

``converters.sb3.load_weights(new_algo, result, continue_from=old_algo, ...)`` loads the surgery's
weights, then carries, each part switchable. Unspecified parts follow ``RECIPE``, the study's
choice (below: the exploration rate and the replay buffer on, the optimiser and the counters off);
a part that does not act on the algorithm (an on-policy agent has no buffer and no exploration
schedule) is always skipped and named under ``skipped`` in the result; a part that acts but cannot
be carried (a buffer kind refused below, an old agent that never stepped) is skipped when it comes
from the recipe and refused in one line when asked for explicitly:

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
    off-policy agents (``ReplayBuffer``, ``DictReplayBuffer``): the old transitions in the new spaces,
    oldest first, every array mapped along its unit axis by the unit ids of its ONNX port:

    - observations (``obs``; a Dict key ``<key>``: the graph input ``obs.<key>``): features, or an
      image's channels, the new agent has and the old one had not are zero (what ``preserve``
      assumes), removed ones dropped; an unchanged key (an image) is copied as it is; a new Dict key
      is zeros, a removed one dropped;
    - Discrete actions (``q``, ``quantiles``, ``action_logits``): renumbered, a transition whose
      action the new agent lacks is dropped;
    - Box actions (SAC ``action_mean``, TD3/DDPG ``action``): column by column; a new action
      dimension is 0 in the old transitions (SB3 stores a Box agent's actions scaled to
      [-1, 1]: 0 is the middle of the range; the old agent had no such actuator), a removed one's
      column is dropped and the transition stays.

    The new agent's ``learning_starts`` is lowered by the number of transitions carried (the buffer
    is not empty, so learning need not wait for it to fill).  Refused, one line and before anything
    is loaded: a space that changed size with no paired port whose unit ids map it, a shape that
    changed beyond the unit axis (an image's height or width), a change between a Dict and a Box or
    between Discrete and Box actions, ``HerReplayBuffer``, ``optimize_memory_usage``.

Levers for the first updates of PPO/A2C (``converters.sb3_warmup``), off unless asked for:
``lr_warmup=N`` (and ``lr_warmup_scale``), ``freeze_copied=N``, ``value_warmup=N``; each counts N
updates after the load (the campaign of issue 22 measured them: experiments/RESULTS.md).

Always, not a part: PPO/A2C with Box actions keep ``policy.log_std`` outside the graph; the old
entries of the action units that survived (matched by the ids of ``action_mean``) are copied, new
units keep the new agent's init (with the ``optimizer`` part, its Adam moments follow the same way).
With gSDE (``log_std`` [features, actions]) only when the number of features is unchanged; else it is
left at the new agent's init and the returned ``log_std`` says so.

Needs the surgery's Result (``onnx_surgery.surgery(...)``: it holds the plan); the spaces are matched
by the unit ids of the ONNX ports (the observation inputs and the action output)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from . import ConversionError
from . import _common as C
from . import optimizer_state as O
from . import sb3_policies as P
from . import sb3_warmup as W

# The recipe the study in experiments/ chose by its rule (experiments/RESULTS.md, "Continuing to
# train"): on the tuning seeds of three CartPole DQN surgeries, shrink and perturb on top of the
# preserving copy, with the old agent's replay buffer and its exploration rate (no restart at 1.0),
# scored best; carrying Adam's moments or the counters did not help.  A part that does not act on
# an algorithm (no buffer, no exploration schedule: PPO, A2C, RecurrentPPO) is skipped.
RECIPE = {"optimizer": False, "exploration": True, "counters": False, "replay_buffer": True}
# ... and the surgery it was measured with: onnx_surgery.surgery(old, new, **RECIPE_SURGERY): every
# weight becomes 0.8 x the preserving copy + 0.2 x the new model's own initialisation (Ash and Adams
# 2020), which moves the function by design.
RECIPE_SURGERY = {"init": "preserve", "perturb": "shrink:0.8:0.2"}
PARTS = tuple(RECIPE)


def load_continuing(algo: Any, result: Any, old_algo: Any, *, strict: bool = True, **parts: Any) -> dict:
    """Load ``result`` into ``algo`` and carry the parts of ``old_algo``'s state (see the module
    doc); unspecified parts follow RECIPE.  Returns what was carried, part by part.

    What ``converters.sb3.load_weights(..., continue_from=old_algo)`` runs. Every check that can
    refuse runs before anything is loaded.

    Args:
        algo: the new algorithm.
        result: the surgery's ``Result`` (not a file: the plan says where each old position went).
        old_algo: the old algorithm, of the same type.
        strict: as in ``converters.sb3.load_weights``.
        **parts: ``optimizer``, ``exploration``, ``counters``, ``replay_buffer``: True or False;
            the levers ``lr_warmup``, ``lr_warmup_scale``, ``freeze_copied``, ``value_warmup``
            (``converters.sb3_warmup``).

    Returns:
        What was carried, part by part, and why a part was skipped.

    Raises:
        ConversionError: an unknown part, a file instead of a Result, agents of different types, or
            a part asked for that cannot be carried.

    Examples:
        >>> done = load_continuing(new, result, old, optimizer=True)
    """
    levers = {k: parts.pop(k) for k in W.LEVERS if k in parts}
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ConversionError(
            f"continue_from: unknown part(s) {unknown}; the parts are {list(PARTS)}, the levers {list(W.LEVERS)}"
        )
    plan = getattr(result, "plan", None)
    if plan is None:
        raise ConversionError(
            "continue_from needs the surgery's Result (onnx_surgery.surgery(...)), "
            "not a file: the plan says where each old position went"
        )
    if type(old_algo) is not type(algo):
        raise ConversionError(
            f"continue_from: the old agent is a {type(old_algo).__name__}, the new one a {type(algo).__name__}"
        )
    want = dict(RECIPE, **{k: C.check_flag(v, f"{k}=") for k, v in parts.items()})
    levers = W.check(algo, levers)
    # every check that can refuse runs before anything is loaded: a refusal leaves algo as it was
    skipped, buffer = _prepare_parts(algo, old_algo, plan, want, parts)
    log_std = _prepare_log_std(algo, old_algo, plan)
    if want["optimizer"]:
        _check_optimizers(algo, old_algo)
    model = result.model
    loaded = P.load_policy(algo, model, strict=strict, reset_optimizer=True)
    done: dict[str, Any] = {"loaded": list(loaded)}
    if log_std is not None:  # part of the weights (outside the graph), not a switchable part
        done["log_std"] = _carry_log_std(algo, old_algo, log_std, moments=want["optimizer"])
    if want["optimizer"]:
        done["optimizer"] = _carry_optimizer(algo, old_algo, plan, model)
    if want["exploration"] and "exploration" not in skipped:
        done["exploration"] = _carry_exploration(algo, old_algo)
    if want["counters"]:
        for name in ("num_timesteps", "_n_updates", "_n_calls", "_episode_num"):
            if hasattr(old_algo, name):
                setattr(algo, name, getattr(old_algo, name))
        done["counters"] = {"num_timesteps": algo.num_timesteps, "_n_updates": getattr(algo, "_n_updates", 0)}
    if buffer is not None:
        done["replay_buffer"] = _carry_buffer(algo, old_algo, buffer)
    warmup = W.install(algo, result, levers)  # after the counters: it counts updates from here
    if warmup is not None:
        done["warmup"] = warmup
    if skipped:
        done["skipped"] = skipped
    return done


def _prepare_parts(algo, old_algo, plan, want: dict, parts: dict) -> tuple[dict[str, str], dict | None]:
    """The parts skipped (and why), and the buffer's carry prepared.  A part asked for explicitly is
    refused when it cannot be carried; a part the recipe asks for by default is skipped instead, and
    the result says why."""
    skipped: dict[str, str] = {}
    # parts that do not act on this algorithm (an on-policy agent): always skipped, and named
    if want["exploration"] and not hasattr(algo, "exploration_schedule"):
        skipped["exploration"] = f"{type(algo).__name__} has no exploration schedule"
    if want["replay_buffer"] and getattr(old_algo, "replay_buffer", None) is None:
        skipped["replay_buffer"] = f"the old {type(old_algo).__name__} has no replay buffer"
    buffer = None
    if want["replay_buffer"] and "replay_buffer" not in skipped:
        try:
            buffer = _prepare_buffer(algo, old_algo, plan)
        except ConversionError as e:
            if "replay_buffer" in parts:
                raise
            skipped["replay_buffer"] = str(e)
    # the old rate is what its schedule reached; an old agent that never stepped reached none (SB3
    # starts exploration_rate at 0.0, which would mean never exploring)
    if want["exploration"] and "exploration" not in skipped and getattr(old_algo, "num_timesteps", 0) == 0:
        why = "the old agent never stepped: it has no exploration rate to continue from"
        if "exploration" in parts:
            raise ConversionError(f"continue_from: exploration: {why}")
        skipped["exploration"] = why
    return skipped, buffer


# ---------------------------------------------------------------- log_std


def _prepare_log_std(algo, old_algo, plan) -> dict | None:
    """PPO/A2C with Box actions keep ``policy.log_std`` outside the graph: [actions], or with gSDE
    [features, actions] ([features, 1] without full_std).  Which old entry each new one takes, or
    why it is left at the new agent's init; None when either agent has none."""
    old_p, new_p = getattr(old_algo.policy, "log_std", None), getattr(algo.policy, "log_std", None)
    if not (isinstance(old_p, torch.nn.Parameter) and isinstance(new_p, torch.nn.Parameter)):
        return None
    n_new = int(new_p.shape[-1])
    if old_p.dim() != new_p.dim():
        return {"left": "gSDE in one agent only: the new agent's init kept", "new": n_new}
    if old_p.dim() == 2 and old_p.shape[0] != new_p.shape[0]:
        return {
            "left": f"the gSDE features changed ({old_p.shape[0]} -> {new_p.shape[0]}): the new agent's init kept",
            "new": n_new,
        }
    full = (getattr(old_algo.policy, "full_std", True), getattr(algo.policy, "full_std", True))
    if old_p.dim() == 2 and not all(full):  # full_std=False: one column, whatever the actions
        if full[0] != full[1]:
            return {"left": "gSDE full_std differs: the new agent's init kept", "new": n_new}
        return {"index": np.zeros(1, dtype=np.int64)}
    a_old, a_new = O.port_units(plan, "output", "action_mean")
    if (a_old is None or a_new is None) and old_p.shape[-1] != n_new:
        return {
            "left": "the actions changed and the surgery paired no action_mean with unit ids: the new "
            "agent's init kept",
            "new": n_new,
        }
    return {"index": O.unit_index(a_old, a_new, int(old_p.shape[-1]), n_new, "action space")}


def _carry_log_std(algo, old_algo, prep: dict, *, moments: bool) -> dict:
    """Surviving action units keep the old log_std (and, with the optimiser part, its Adam moments);
    new ones the new agent's init."""
    if "index" not in prep:
        return {"carried": 0, "new": prep["new"], "left": prep["left"]}
    idx = prep["index"]
    sel = np.flatnonzero(idx >= 0)
    old_p, new_p = old_algo.policy.log_std, algo.policy.log_std
    src = torch.as_tensor(idx[sel], device=old_p.device)
    dst = torch.as_tensor(sel, device=new_p.device)
    with torch.no_grad():
        new_p[..., dst] = old_p[..., src].to(new_p.device, new_p.dtype)
    out = {"carried": int(len(sel)), "new": int(len(idx) - len(sel))}
    old_state = old_algo.policy.optimizer.state.get(old_p) if moments else None
    if old_state:
        state = {}
        for k, v in old_state.items():
            if torch.is_tensor(v) and v.shape == old_p.shape:
                moved = torch.zeros_like(new_p.detach())
                moved[..., dst] = v[..., src].to(moved.device, moved.dtype)
                state[k] = moved
            else:  # step
                state[k] = v.clone() if torch.is_tensor(v) else v
        algo.policy.optimizer.state[new_p] = state
        out["moments"] = True
    return out


# ---------------------------------------------------------------- optimiser


def _carry_optimizer(algo, old_algo, plan, new_model) -> dict:
    kind = P.algo_kind(algo)
    old_mod, new_mod = P.policy_spec(old_algo, kind).module, P.policy_spec(algo, kind).module
    holders = list(zip(P.optimizer_holders(old_algo), P.optimizer_holders(algo)))
    if not holders:
        return {"carried": [], "fresh": []}
    out: dict = {"carried": [], "fresh": []}
    for old_h, new_h in holders:
        part = O.carry(old_h.optimizer, new_h.optimizer, old_mod, new_mod, plan, new_model)
        out["carried"] += part["carried"]
        out["fresh"] += part["fresh"]
    return out


def _check_optimizers(algo, old_algo) -> None:
    for old_h, new_h in zip(P.optimizer_holders(old_algo), P.optimizer_holders(algo)):
        old_opt, new_opt = old_h.optimizer, new_h.optimizer
        if type(old_opt) is not type(new_opt):
            raise ConversionError(
                f"continue_from: optimiser {type(old_opt).__name__} in the old agent, "
                f"{type(new_opt).__name__} in the new one"
            )


# ---------------------------------------------------------------- exploration


def _carry_exploration(algo, old_algo) -> dict:
    try:
        from stable_baselines3.common.utils import LinearSchedule

        def linear(a, b, f):
            return LinearSchedule(a, b, f)
    except ImportError:  # SB3 < 2.6
        from stable_baselines3.common.utils import get_linear_fn as linear  # type: ignore[no-redef]
    start = float(old_algo.exploration_rate)
    algo.exploration_initial_eps = start
    algo.exploration_schedule = linear(start, algo.exploration_final_eps, algo.exploration_fraction)
    algo.exploration_rate = start
    return {"start": start, "final": float(algo.exploration_final_eps)}


# ---------------------------------------------------------------- replay buffer


def _without(shape: tuple, axis: int) -> tuple:
    """`shape` without its `axis`: the part of an observation's shape the units do not touch."""
    return shape[:axis] + shape[axis + 1 :]


def _take_units(x: np.ndarray, idx: np.ndarray, axis: int, shape, dtype) -> np.ndarray:
    """x [N, *old shape] -> [N, *shape]: position j of `axis` (of a sample) is old position idx[j],
    zero where idx[j] is -1."""
    out = np.zeros((len(x), *shape), dtype=dtype)
    sel = np.flatnonzero(idx >= 0)
    put: list[Any] = [slice(None)] * out.ndim
    put[axis + 1] = sel
    out[tuple(put)] = np.take(x, idx[sel], axis=axis + 1)
    return out


def _obs_maps(plan, old_b, new_b) -> tuple[dict, list]:
    """For each new observation key (None for a plain Box): (old key, index along the unit axis,
    unit axis) or None (a new key: zeros); and the old keys no new key reads.  A plain Box is
    mapped as a Dict of one key, through the graph input ``obs`` (a Dict key: ``obs.<key>``)."""
    old_dict, new_dict = isinstance(old_b.obs_shape, dict), isinstance(new_b.obs_shape, dict)
    if old_dict != new_dict:
        raise ConversionError(
            "continue_from: the observation space changed between a Dict and a Box; the replay buffer cannot be carried"
        )
    old_shapes = dict(old_b.obs_shape) if old_dict else {None: tuple(old_b.obs_shape)}
    new_shapes = dict(new_b.obs_shape) if new_dict else {None: tuple(new_b.obs_shape)}
    key_of = {_obs_port(k): k for k in old_shapes}
    ports = {p.name: p for p in plan.ports if p.kind == "input" and p.status != "removed"}
    maps: dict = {}
    for key, shape in new_shapes.items():
        name = _obs_port(key)
        p = ports.get(name)
        old_key = key_of.get(p.old_name if p is not None else name, "<none>")
        if (p is not None and p.status == "new") or old_key not in old_shapes:
            maps[key] = None
            continue
        old_shape = tuple(old_shapes[old_key])
        old_port = plan.old.inputs.get(_obs_port(old_key))
        new_port = plan.new.inputs.get(name)
        axis = new_port.axis - 1 if new_port is not None and new_port.axis else None  # no batch axis
        if axis is None or old_port is None or old_port.axis != new_port.axis:
            if old_shape != tuple(shape):
                raise ConversionError(
                    f"continue_from: observation {name!r} changed shape {list(old_shape)} -> "
                    f"{list(shape)} and has no unit axis to map it by"
                )
            maps[key] = (old_key, np.arange(shape[0]) if shape else np.zeros(0, np.int64), 0)
            continue
        if len(old_shape) != len(shape) or _without(old_shape, axis) != _without(tuple(shape), axis):
            raise ConversionError(
                f"continue_from: observation {name!r} changed shape {list(old_shape)} -> "
                f"{list(shape)} beyond its unit axis {axis}; the replay buffer cannot be carried"
            )
        idx = O.unit_index(old_port.units, new_port.units, old_shape[axis], shape[axis], f"observation {name!r}")
        maps[key] = (old_key, idx, axis)
    read = {m[0] for m in maps.values() if m is not None}
    return maps, [_obs_port(k) for k in old_shapes if k not in read]


def _action_index(plan, old_b, new_b) -> tuple[str, np.ndarray]:
    """("discrete", new action of each old one or -1) or ("box", old column of each new one or -1)."""
    import gymnasium as gym

    old_s, new_s = old_b.action_space, new_b.action_space
    port = _action_port(plan)
    a_old, a_new = O.port_units(plan, "output", port)
    if port == "quantiles" and a_old is not None and a_new is not None:  # "<action>:q0" come first
        a_old = [u.rsplit(":q", 1)[0] for u in a_old[: int(old_s.n)]]
        a_new = [u.rsplit(":q", 1)[0] for u in a_new[: int(new_s.n)]]
    if isinstance(new_s, gym.spaces.Discrete) and isinstance(old_s, gym.spaces.Discrete):
        a_idx = O.unit_index(a_old, a_new, int(old_s.n), int(new_s.n), "action space")
        to_new = np.full(int(old_s.n), -1, dtype=np.int64)
        to_new[a_idx[a_idx >= 0]] = np.flatnonzero(a_idx >= 0)
        return "discrete", to_new
    if isinstance(new_s, gym.spaces.Box) and isinstance(old_s, gym.spaces.Box):
        return "box", O.unit_index(a_old, a_new, old_b.action_dim, new_b.action_dim, "action space")
    what = (
        f"is {type(new_s).__name__}"
        if type(old_s) is type(new_s)
        else f"changed from {type(old_s).__name__} to {type(new_s).__name__}"
    )
    raise ConversionError(
        f"continue_from: the action space {what}; the replay buffer can be carried for Discrete and Box actions only"
    )


def _prepare_buffer(algo, old_algo, plan) -> dict:
    """Every check and index of the buffer's carry, before anything is loaded (nothing half-done)."""
    from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

    old_b, new_b = old_algo.replay_buffer, algo.replay_buffer
    if new_b is None:
        raise ConversionError("continue_from: the new agent has no replay buffer")
    for b in (old_b, new_b):  # HerReplayBuffer also keeps episode bounds: not mapped here
        if type(b) not in (ReplayBuffer, DictReplayBuffer):
            raise ConversionError(
                f"continue_from: a {type(b).__name__} cannot be carried (a ReplayBuffer or DictReplayBuffer can)"
            )
    if getattr(old_b, "optimize_memory_usage", False) or getattr(new_b, "optimize_memory_usage", False):
        raise ConversionError("continue_from: replay buffers with optimize_memory_usage are not supported")
    maps, dropped_keys = _obs_maps(plan, old_b, new_b)
    kind, index = _action_index(plan, old_b, new_b)
    return {"maps": maps, "dropped_keys": dropped_keys, "actions": (kind, index)}


def _carry_buffer(algo, old_algo, prep: dict) -> dict:
    old_b, new_b = old_algo.replay_buffer, algo.replay_buffer
    maps = prep["maps"]
    n = old_b.buffer_size if old_b.full else old_b.pos
    order = (
        np.concatenate([np.arange(old_b.pos, old_b.buffer_size), np.arange(old_b.pos)]) if old_b.full else np.arange(n)
    )
    flat = lambda a: a[order].reshape(n * old_b.n_envs, *a.shape[2:])  # noqa: E731  oldest first
    as_dict = lambda o: o if isinstance(o, dict) else {None: o}  # noqa: E731
    act, rew, done = flat(old_b.actions), flat(old_b.rewards), flat(old_b.dones)
    tout = flat(old_b.timeouts) if getattr(old_b, "timeouts", None) is not None else np.zeros_like(done)
    kind, index = prep["actions"]
    info: dict = {}
    if kind == "discrete":
        mapped = index[act.reshape(-1).astype(np.int64)]
        keep = mapped >= 0
        act = mapped.reshape(act.shape).astype(new_b.actions.dtype)
    else:
        # column j of the new action is old column index[j]; a new actuator gets 0: the actions are
        # stored scaled to [-1, 1] (SB3 scales every Box agent's actions), where 0 is the middle
        keep = np.ones(len(act), dtype=bool)
        act = _take_units(act, index, 0, (new_b.action_dim,), new_b.actions.dtype)
        info["action_columns"] = {
            "carried": int((index >= 0).sum()),
            "new": int((index < 0).sum()),
            "dropped": int(old_b.action_dim - len(set(index[index >= 0].tolist()))),
        }
    new_shapes = as_dict(new_b.obs_shape)
    dtypes = {k: v.dtype for k, v in as_dict(new_b.observations).items()}

    def map_obs(stored) -> dict:
        old, out = as_dict(stored), {}
        for key, m in maps.items():
            if m is None:  # a new key: zeros, as a new feature
                out[key] = np.zeros((int(keep.sum()), *new_shapes[key]), dtype=dtypes[key])
            else:
                out[key] = _take_units(flat(old[m[0]])[keep], m[1], m[2], new_shapes[key], dtypes[key])
        return out

    obs, nxt = map_obs(old_b.observations), map_obs(old_b.next_observations)
    act, rew, done, tout = act[keep], rew[keep], done[keep], tout[keep]
    k = new_b.n_envs
    rows = min(len(act) // k, new_b.buffer_size)
    take = slice(len(act) - rows * k, len(act))  # the most recent that fill whole rows
    shape = lambda a: a[take].reshape(rows, k, *a.shape[1:])  # noqa: E731
    for key in maps:
        as_dict(new_b.observations)[key][:rows] = shape(obs[key])
        as_dict(new_b.next_observations)[key][:rows] = shape(nxt[key])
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
    units = {
        _obs_port(key): (
            {"carried": 0, "new": int(new_shapes[key][0])}
            if m is None
            else {"carried": int((m[1] >= 0).sum()), "new": int((m[1] < 0).sum())}
        )
        for key, m in maps.items()
    }
    # unfit: the oldest that did not fit (a smaller new buffer; with k envs it takes whole rows of k)
    return {
        "transitions": carried,
        "dropped_actions": int((~keep).sum()),
        "old": int(n * old_b.n_envs),
        "unfit": int(keep.sum()) - carried,
        "learning_starts": int(getattr(algo, "learning_starts", 0)),
        "observations": units,
        "dropped_keys": prep["dropped_keys"],
        **info,
    }


def _obs_port(key: str | None) -> str:
    """The graph input of an observation key (None: a plain Box), as converters.sb3 names it."""
    return "obs" if key is None else f"obs.{key}"


def _action_port(plan) -> str | None:
    names = [o for o in plan.new.outputs]
    for n in ("q", "quantiles", "action_logits", "action_mean", "action"):
        if n in names:
            return n
    return names[0] if names else None
