"""The RLlib RLModules ``converters.rllib`` exports, and the torch module each one is exported as.

Each wrapper holds the RLModule's own networks under their attribute names (``encoder``, ``pi``,
``vf``, ...), so that the parameters of the exported graph have the RLModule's own ``state_dict``
names, and calls the RLModule's forward pieces on a batch ``{"obs": obs}``; the target networks
(DQN, SAC) are left out: they are copies, refreshed from the online networks after a load.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from . import ConversionError

SUPPORTED = ("PPO", "APPO", "IMPALA", "DQN", "SAC")
HELP = (
    f"supported: RLlib new API stack torch RLModules of {', '.join(SUPPORTED)} with the default MLP or "
    "CNN encoder (PPO's also the LSTM one), on a Box observation space; for anything else export the "
    "module's networks with onnx_surgery.converters.torch"
)


@dataclass
class Spec:
    """How one RLModule becomes a graph: the torch module exported, its graph input and output
    names, and (``use_lstm``) the paths of the recurrent state's tensors.

    Examples:
        >>> module_spec(module).output_names
        ['action_dist_inputs', 'value']
    """

    kind: str  # "ppo" (PPO, APPO, IMPALA), "dqn" or "sac"
    net: nn.Module  # the wrapper that is exported
    input_names: list[str]
    output_names: list[str]
    states: list[tuple[str, ...]] = field(default_factory=list)  # use_lstm: the state's paths, in order

    @property
    def recurrent(self) -> bool:
        return bool(self.states)


class _Net(nn.Module):
    """The RLModule's networks under their own names, the target networks left out."""

    def __init__(self, module: Any) -> None:
        super().__init__()
        self._module = [module]  # not a submodule: the parameter names stay the RLModule's
        targets = {id(t) for _, t in target_pairs(module)}
        for name, child in module.named_children():
            if id(child) not in targets:
                setattr(self, name, child)

    @property
    def module(self) -> Any:
        return self._module[0]


class _ActorCritic(_Net):
    """PPO's DefaultPPOTorchRLModule (APPO, IMPALA): obs -> (action_dist_inputs, value [B, 1]).

    The value is the head's [B, 1], not compute_values' squeezed [B]: the core's unit flow does not
    follow a Squeeze of a one-unit axis down to a 1-D output."""

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.module.forward_train({"obs": obs})
        return out["action_dist_inputs"], self.module.vf(out["embeddings"])


class _RecurrentActorCritic(_Net):
    """PPO with ``use_lstm``: (obs [B, T, F], the state's tensors [B, layers, cells]) ->
    (action_dist_inputs [B, T, A], value [B, T, 1], the state's next tensors), a sequence of T steps
    from the given state, as the learner runs it (the env runner runs T = 1)."""

    def __init__(self, module: Any, states: list[tuple[str, ...]]) -> None:
        super().__init__(module)
        self._states = states

    # named positional parameters, not *args: torch.export wants one dynamic shape per input
    def forward(self, obs: torch.Tensor, s0: Any, s1: Any = None, s2: Any = None, s3: Any = None) -> Any:
        given = [t for t in (s0, s1, s2, s3) if t is not None]
        state: dict = {}
        for path, tensor in zip(self._states, given):
            inner = state
            for key in path[:-1]:
                inner = inner.setdefault(key, {})
            inner[path[-1]] = tensor
        out = self.module.forward_train({"obs": obs, "state_in": state})
        nxt = out["state_out"]
        outs = []
        for path in self._states:
            inner = nxt
            for key in path:
                inner = inner[key]
            outs.append(inner)
        return (out["action_dist_inputs"], self.module.vf(out["embeddings"]), *outs)


def state_paths(tree: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """The leaves of a nested state dict, in order.

    Args:
        tree: a recurrent RLModule's state (``get_initial_state()``), a dict of dicts of tensors.
        prefix: the keys above ``tree``.

    Returns:
        The key path of each tensor.

    Examples:
        >>> state_paths({"actor": {"h": h, "c": c}})
        [('actor', 'h'), ('actor', 'c')]
    """
    if isinstance(tree, dict):
        return [p for k in tree for p in state_paths(tree[k], (*prefix, str(k)))]
    return [prefix]


class _QNet(_Net):
    """DQN's DefaultDQNTorchRLModule: obs -> Q-values [B, actions]; dueling: obs -> (advantages
    [B, actions], state_value [B, 1]), from which compute_q_values makes the Q-values
    ``advantages - advantages.mean(-1) + state_value``: that sum broadcasts one unit over all
    the actions, which the core's unit flow does not follow, so the graph stops at the heads."""

    def forward(self, obs: torch.Tensor) -> Any:
        from ray.rllib.core.models.base import ENCODER_OUT

        m = self.module
        features = m.encoder({"obs": obs})[ENCODER_OUT]
        if not m.uses_dueling:
            return m.af(features)
        return m.af(features), m.vf(features)


class _SoftActorCritic(_Net):
    """SAC's DefaultSACTorchRLModule (Box actions): (obs, actions) -> (action_dist_inputs, q, q_twin),
    the Q-values [B, 1] (not squeezed, as PPO's value)."""

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        from ray.rllib.core.models.base import ENCODER_OUT

        m = self.module
        pi = m.pi(m.pi_encoder({"obs": obs})[ENCODER_OUT])
        batch = {"obs": obs, "actions": actions}
        qs = [m.qf(m.qf_encoder(batch)[ENCODER_OUT])]
        if m.twin_q:
            qs.append(m.qf_twin(m.qf_twin_encoder(batch)[ENCODER_OUT]))
        return (pi, *qs)


def target_pairs(module: Any) -> list[tuple[nn.Module, nn.Module]]:
    """The (online, target) network pairs of an RLModule with target networks (DQN, SAC, APPO).

    Args:
        module: an RLModule.

    Returns:
        The pairs; none for a module without target networks, or before its learner made them.

    Examples:
        >>> [type(t).__name__ for _, t in target_pairs(dqn_module)]
        ['TorchMLPEncoder', 'TorchMLPHead', 'TorchMLPHead']
    """
    get = getattr(module, "get_target_network_pairs", None)
    if get is None:
        return []
    try:
        return list(get())
    except AttributeError:  # the targets are made by the learner (make_target_networks)
        return []


def sync_targets(module: Any) -> None:
    """Copy the online networks into their targets (the learner's hard update), in place.

    Args:
        module: an RLModule (one without target networks is left as it is).

    Examples:
        >>> sync_targets(dqn_module)
    """
    for online, target in target_pairs(module):
        target.load_state_dict(online.state_dict())


def module_spec(module: Any) -> Spec:
    """The graph an RLModule becomes.

    Args:
        module: a torch RLModule (the full one, not an env runner's inference-only copy).

    Returns:
        Its ``Spec``.

    Raises:
        ConversionError: one line saying what is supported, for any other module.

    Examples:
        >>> module_spec(ppo_module).input_names
        ['obs']
    """
    import gymnasium as gym
    from ray.rllib.algorithms.dqn.torch.default_dqn_torch_rl_module import DefaultDQNTorchRLModule
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
    from ray.rllib.algorithms.sac.torch.default_sac_torch_rl_module import DefaultSACTorchRLModule
    from ray.rllib.core.rl_module.torch import TorchRLModule

    what = type(module).__name__
    if not isinstance(module, TorchRLModule):
        raise ConversionError(f"{what} is not a torch RLModule; {HELP}")
    if module.inference_only:
        raise ConversionError(
            f"{what} is inference-only (an env runner's copy, without the value function); export the "
            f"Algorithm or its learner's module; {HELP}"
        )
    if not isinstance(module.observation_space, gym.spaces.Box):
        raise ConversionError(f"{what}: the observation space is {type(module.observation_space).__name__}; {HELP}")
    if module.is_stateful():
        paths = state_paths(module.get_initial_state())
        if (
            not isinstance(module, DefaultPPOTorchRLModule)
            or len(paths) > 4
            or len(module.observation_space.shape) != 1
        ):
            raise ConversionError(
                f"{what} is stateful: only PPO's LSTM encoder (use_lstm) on a 1-D Box exports with its state; {HELP}"
            )
        names = [".".join(p) for p in paths]
        return Spec(
            "ppo",
            _RecurrentActorCritic(module, paths),
            ["obs"] + [f"state_in.{n}" for n in names],
            ["action_dist_inputs", "value"] + [f"state_out.{n}" for n in names],
            paths,
        )
    if isinstance(module, DefaultPPOTorchRLModule):
        return Spec("ppo", _ActorCritic(module), ["obs"], ["action_dist_inputs", "value"])
    if isinstance(module, DefaultDQNTorchRLModule):
        if module.num_atoms > 1:
            raise ConversionError(f"{what} with num_atoms={module.num_atoms} (distributional Q): {HELP}")
        return Spec("dqn", _QNet(module), ["obs"], ["advantages", "state_value"] if module.uses_dueling else ["q"])
    if isinstance(module, DefaultSACTorchRLModule):
        if not isinstance(module.action_space, gym.spaces.Box):
            raise ConversionError(f"{what} with a {type(module.action_space).__name__} action space; {HELP}")
        outputs = ["action_dist_inputs", "q"] + (["q_twin"] if module.twin_q else [])
        return Spec("sac", _SoftActorCritic(module), ["obs", "actions"], outputs)
    raise ConversionError(f"unsupported RLModule {what}; {HELP}")


def example_inputs(module: Any, spec: Spec, batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Inputs for one run of the graph: samples of the spaces (the module's RNG untouched).

    Args:
        module: the RLModule.
        spec: its ``Spec``.
        batch: the batch size.
        seed: the samples' seed.

    Returns:
        The observations (SAC: and actions; ``use_lstm``: sequences of 3 steps and the state's
        tensors), one tensor per graph input.

    Examples:
        >>> [tuple(t.shape) for t in example_inputs(ppo_module, module_spec(ppo_module))]
        [(2, 4)]
    """
    spaces = [module.observation_space] + ([module.action_space] if spec.kind == "sac" else [])
    steps = 3 if spec.recurrent else 1  # a recurrent module reads sequences [B, T, ...]
    out = []
    for i, space in enumerate(spaces):
        space = copy.deepcopy(space)
        space.seed(seed * 1000 + i)
        samples = np.stack([np.asarray(space.sample()) for _ in range(batch * steps)])
        samples = samples.reshape(batch, steps, *samples.shape[1:]) if spec.recurrent else samples
        out.append(torch.as_tensor(samples).float())
    if spec.recurrent:
        gen = torch.Generator().manual_seed(seed)
        initial = module.get_initial_state()
        for path in spec.states:
            leaf = initial
            for key in path:
                leaf = leaf[key]
            out.append(torch.randn(batch, *torch.as_tensor(leaf).shape, generator=gen))
    return tuple(out)


def obs_axis(module: Any) -> int:
    """The unit axis of the observation input.

    Args:
        module: the RLModule.

    Returns:
        1 for features [B, F], 3 for an image's channels [B, H, W, C], 2 for a recurrent module's
        sequences [B, T, F].

    Raises:
        ConversionError: observations of another rank.

    Examples:
        >>> obs_axis(ppo_module)
        1
    """
    shape = module.observation_space.shape
    if module.is_stateful():
        return 2
    if len(shape) not in (1, 3):
        raise ConversionError(
            f"{type(module).__name__}: observations of shape {list(shape)}; 1-D Boxes and images [H, W, C] are "
            f"supported ({HELP})"
        )
    return len(shape)


def action_units(module: Any, spec: Spec, ids: Sequence[Any] | None) -> dict[str, list[str]]:
    """Unit ids of the graph outputs (and SAC's ``actions`` input) that carry the actions.

    Args:
        module: the RLModule.
        spec: its ``Spec``.
        ids: one id per action (Discrete) or action dimension (Box); None for positions.

    Returns:
        Graph tensor name -> unit ids: Discrete(n) ``"0"``..; a Box's distribution inputs are the
        means then the log-stds, ``"<action>:mean"`` and ``"<action>:log_std"``.

    Raises:
        ConversionError: another action space, or ids of the wrong number.

    Examples:
        >>> action_units(ppo_module, module_spec(ppo_module), ["left", "right"])
        {'action_dist_inputs': ['left', 'right']}
    """
    import gymnasium as gym

    space = module.action_space
    if isinstance(space, gym.spaces.Discrete):
        n = int(space.n)
    elif isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        n = int(space.shape[0])
    else:
        raise ConversionError(f"{type(module).__name__}: action space {space}; Discrete and 1-D Box are supported")
    acts = [str(u) for u in ids] if ids is not None else [str(i) for i in range(n)]
    if len(acts) != n:
        raise ConversionError(f"{len(acts)} action_units given for an action space of {n}")
    if spec.kind == "dqn":
        return {spec.output_names[0]: acts}
    if isinstance(space, gym.spaces.Discrete):
        return {"action_dist_inputs": acts}
    units = {"action_dist_inputs": [f"{a}:mean" for a in acts] + [f"{a}:log_std" for a in acts]}
    if spec.kind == "sac":
        units["actions"] = acts
    return units
