"""Stable-Baselines3 algorithms as torch modules: which algorithm, which graph inputs and
outputs, the wrappers that name its networks, and loading weights back into them.

Shared by ``converters.sb3`` (export, load_weights) and ``converters.sb3_continue`` (carrying
the training state), so that neither imports the other's internals.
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
from . import torch as ct

SUPPORTED = ("A2C", "PPO", "DQN", "SAC", "TD3", "DDPG", "QRDQN", "TQC", "MaskablePPO", "RecurrentPPO")
POLICIES = (
    "MlpPolicy",
    "CnnPolicy (NatureCNN)",
    "MultiInputPolicy (CombinedExtractor)",
    "and their Lstm variants for RecurrentPPO",
)
HELP = (
    f"supported: {', '.join(SUPPORTED)} with {', '.join(POLICIES)}; for anything else "
    f"export the policy's modules with onnx_surgery.converters.torch"
)


# --------------------------------------------------------------------------
# observations: one graph input per array the policy reads
# --------------------------------------------------------------------------


@dataclass
class ObsInput:
    """One graph input of an exported policy: a Box observation, or one key of a Dict observation.

    Examples:
        >>> [(o.name, o.key, o.axis) for o in obs_inputs(DQN("MlpPolicy", "CartPole-v1"))]
        [('obs', None, 1)]
    """

    name: str  # graph input name
    key: str | None  # Dict key, None for a plain Box
    space: Any  # the (sub)space after SB3's wrappers
    image: bool  # channel-first image: unit axis 1

    @property
    def axis(self) -> int:
        return 1 if self.image else len(self.space.shape)


def obs_inputs(algo: Any) -> list[ObsInput]:
    """The graph inputs an algorithm's observation space becomes (``obs``, or ``obs.<key>`` per Dict key).

    Args:
        algo: an SB3 or sb3-contrib algorithm.

    Returns:
        One ObsInput per graph input, in the order the graph reads them.

    Raises:
        ConversionError: an observation (or a Dict key) that is not a Box.

    Examples:
        >>> [o.name for o in obs_inputs(DQN("MlpPolicy", "CartPole-v1"))]
        ['obs']
    """
    import gymnasium as gym
    from stable_baselines3.common.preprocessing import is_image_space

    space = algo.observation_space
    normalize = getattr(algo.policy, "normalize_images", True)

    def one(name: str, key: str | None, sub: Any) -> ObsInput:
        if not isinstance(sub, gym.spaces.Box):
            what = f"key {key!r} of the Dict space" if key else "the observation space"
            raise ConversionError(
                f"{type(algo).__name__}: {what} is {type(sub).__name__}, only Box observations are supported ({HELP})"
            )
        image = len(sub.shape) == 3 and is_image_space(sub, check_channels=False, normalized_image=not normalize)
        if len(sub.shape) != 1 and not image:
            raise ConversionError(
                f"{type(algo).__name__}: observation {name!r} has shape {list(sub.shape)}; "
                f"supported are 1-D Boxes and channel-first images ({HELP})"
            )
        return ObsInput(name, key, sub, image)

    if isinstance(space, gym.spaces.Dict):
        return [one(f"obs.{k}", k, s) for k, s in space.spaces.items()]
    return [one("obs", None, space)]


def example_obs(algo: Any, inputs: list[ObsInput], batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Sampled observations, one tensor per graph input, for the export and its check.

    Args:
        algo: the algorithm (its device).
        inputs: the graph inputs, from ``obs_inputs``.
        batch: the number of observations per input.
        seed: the seed of the samples (the algorithm's own spaces are not touched).

    Returns:
        One tensor per input, ``[batch, ...]``.

    Examples:
        >>> dqn = DQN("MlpPolicy", "CartPole-v1")
        >>> [tuple(t.shape) for t in example_obs(dqn, obs_inputs(dqn))]
        [(2, 4)]
    """
    out = []
    for i, inp in enumerate(inputs):
        space = copy.deepcopy(inp.space)  # do not touch the algo's RNG
        space.seed(seed * 1000 + i)
        obs = np.stack([np.asarray(space.sample()) for _ in range(batch)])
        out.append(torch.as_tensor(obs, device=algo.device))
    return tuple(out)


class _Net(nn.Module):
    """Base of the wrappers: rebuilds SB3's observation (a tensor or a dict) from the graph inputs."""

    def __init__(self, keys: Sequence[str | None]) -> None:
        super().__init__()
        self._keys = list(keys)

    def _obs(self, tensors: Sequence[torch.Tensor]) -> Any:
        if self._keys[0] is None:
            return tensors[0]
        return dict(zip(self._keys, tensors))

    # named positional parameters, not *args: torch.export wants one dynamic shape per input
    def forward(
        self,
        x0: torch.Tensor,
        x1: Any = None,
        x2: Any = None,
        x3: Any = None,
        x4: Any = None,
        x5: Any = None,
        x6: Any = None,
        x7: Any = None,
        x8: Any = None,
        x9: Any = None,
        x10: Any = None,
        x11: Any = None,
    ) -> Any:
        args = [a for a in (x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11) if a is not None]
        return self.step(*args)

    def step(self, *args: torch.Tensor) -> Any:
        raise NotImplementedError


MAX_INPUTS = 12


# --------------------------------------------------------------------------
# wrappers: the algorithm's networks under their SB3 attribute names
# --------------------------------------------------------------------------


class _QNet(_Net):
    """DQN's q_net / QR-DQN's quantile_net: obs -> Q-values (flat quantiles)."""

    def __init__(self, net: Any, stack: str, keys: Sequence[str | None]) -> None:
        super().__init__(keys)
        self._net = [net]  # not a submodule: keeps the parameter names short
        self.features_extractor = net.features_extractor
        setattr(self, stack, getattr(net, stack))
        self._stack = stack

    def step(self, *obs: torch.Tensor) -> torch.Tensor:
        net = self._net[0]
        features = net.extract_features(self._obs(obs), net.features_extractor)
        return getattr(self, self._stack)(features)


def _set_extractors(wrapper: nn.Module, policy: Any) -> None:
    if policy.share_features_extractor:
        wrapper.features_extractor = policy.features_extractor
    else:
        wrapper.pi_features_extractor = policy.pi_features_extractor
        wrapper.vf_features_extractor = policy.vf_features_extractor


class _ActorCritic(_Net):
    """obs -> (action logits or mean, value), with the policy's module names."""

    def __init__(self, policy: Any, keys: Sequence[str | None]) -> None:
        super().__init__(keys)
        self._policy = [policy]
        _set_extractors(self, policy)
        self.mlp_extractor = policy.mlp_extractor
        self.action_net = policy.action_net
        self.value_net = policy.value_net

    def step(self, *obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        policy = self._policy[0]
        features = policy.extract_features(self._obs(obs))
        if policy.share_features_extractor:
            latent_pi, latent_vf = self.mlp_extractor(features)
        else:
            pi_features, vf_features = features
            latent_pi = self.mlp_extractor.forward_actor(pi_features)
            latent_vf = self.mlp_extractor.forward_critic(vf_features)
        return self.action_net(latent_pi), self.value_net(latent_vf)


class _OffPolicyActorCritic(_Net):
    """(obs, actions) -> actor outputs, then one output per critic.

    Written out rather than calling actor() and critic(): with a shared features extractor the
    features are computed once, so that its layers appear once in the graph."""

    def __init__(self, policy: Any, keys: Sequence[str | None], squashed: bool) -> None:
        super().__init__(keys)
        self.actor = policy.actor
        self.critic = policy.critic
        self._squashed = squashed  # SAC/TQC: mean and log_std; TD3/DDPG: the action
        self._shared = policy.critic.features_extractor is policy.actor.features_extractor

    def step(self, *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN

        obs, actions = self._obs(args[:-1]), args[-1]
        actor, critic = self.actor, self.critic
        features = actor.extract_features(obs, actor.features_extractor)
        if self._squashed:
            latent = actor.latent_pi(features)
            log_std = torch.clamp(actor.log_std(latent), LOG_STD_MIN, LOG_STD_MAX)
            head: tuple[torch.Tensor, ...] = (actor.mu(latent), log_std)
        else:
            head = (actor.mu(features),)
        if not self._shared:
            features = critic.extract_features(obs, critic.features_extractor)
        q_input = torch.cat([features, actions], dim=1)
        return (*head, *(qf(q_input) for qf in critic.q_networks))


class _RecurrentActorCritic(_Net):
    """One environment step of a RecurrentActorCriticPolicy."""

    def __init__(self, policy: Any, keys: Sequence[str | None]) -> None:
        super().__init__(keys)
        self._policy = [policy]
        _set_extractors(self, policy)
        self.lstm_actor = policy.lstm_actor
        self.lstm_critic = policy.lstm_critic  # None without a critic LSTM
        self.critic = policy.critic  # Linear when neither shared nor critic LSTM
        self.shared_lstm = bool(policy.shared_lstm)
        self.mlp_extractor = policy.mlp_extractor
        self.action_net = policy.action_net
        self.value_net = policy.value_net
        self._n_obs = len(keys)

    @property
    def has_vf_states(self) -> bool:
        return self.lstm_critic is not None

    def step(self, *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        n = self._n_obs
        obs = self._obs(args[:n])
        if self.has_vf_states:
            h_pi, c_pi, h_vf, c_vf, episode_start = args[n:]
        else:
            (h_pi, c_pi, episode_start), h_vf, c_vf = args[n:], None, None
        policy = self._policy[0]
        features = policy.extract_features(obs)
        if policy.share_features_extractor:
            pi_features = vf_features = features
        else:
            pi_features, vf_features = features
        keep = (1.0 - episode_start).reshape(1, -1, 1)
        out_pi, (h_pi_out, c_pi_out) = self.lstm_actor(pi_features.unsqueeze(0), (keep * h_pi, keep * c_pi))
        latent_pi = out_pi.squeeze(0)
        vf_states: tuple[torch.Tensor, ...] = ()
        if self.lstm_critic is not None:
            out_vf, (h_vf_out, c_vf_out) = self.lstm_critic(vf_features.unsqueeze(0), (keep * h_vf, keep * c_vf))
            latent_vf = out_vf.squeeze(0)
            vf_states = (h_vf_out, c_vf_out)
        elif self.shared_lstm:
            latent_vf = latent_pi
        else:
            latent_vf = self.critic(vf_features)
        latent_pi = self.mlp_extractor.forward_actor(latent_pi)
        latent_vf = self.mlp_extractor.forward_critic(latent_vf)
        return (self.action_net(latent_pi), self.value_net(latent_vf), h_pi_out, c_pi_out, *vf_states)


# --------------------------------------------------------------------------
# which algorithm
# --------------------------------------------------------------------------


def _classes() -> dict[str, Any]:
    import stable_baselines3 as sb3

    found = {n: getattr(sb3, n) for n in ("A2C", "PPO", "DQN", "SAC", "TD3", "DDPG")}
    try:
        import sb3_contrib
    except ImportError:  # pragma: no cover - sb3-contrib not installed
        return found
    for n in ("QRDQN", "TQC", "MaskablePPO", "RecurrentPPO"):
        found[n] = getattr(sb3_contrib, n)
    return found


_KIND = {
    "RecurrentPPO": "recurrent",
    "DQN": "dqn",
    "QRDQN": "qrdqn",
    "PPO": "actor_critic",
    "A2C": "actor_critic",
    "MaskablePPO": "actor_critic",
    "SAC": "sac",
    "TQC": "tqc",
    "TD3": "td3",
    "DDPG": "td3",
}


def algo_kind(algo: Any) -> str:
    """Which kind of graph an algorithm exports as (the most derived class first).

    Args:
        algo: an SB3 or sb3-contrib algorithm.

    Returns:
        The kind: ``"dqn"``, ``"qrdqn"``, ``"actor_critic"``, ``"recurrent"``, ``"sac"``, ...

    Raises:
        ConversionError: an unsupported algorithm, or a setting of it (gSDE for SAC/TQC).

    Examples:
        >>> algo_kind(DQN("MlpPolicy", "CartPole-v1"))
        'dqn'
    """
    classes = _classes()
    # the most derived class first (DDPG is a TD3, RecurrentPPO and MaskablePPO are not PPOs)
    for name in ("RecurrentPPO", "MaskablePPO", "QRDQN", "TQC", "DDPG", "TD3", "SAC", "DQN", "PPO", "A2C"):
        cls = classes.get(name)
        if cls is not None and isinstance(algo, cls):
            kind = _KIND[name]
            break
    else:
        raise ConversionError(f"unsupported algorithm {type(algo).__name__}; {HELP}")
    policy = algo.policy
    if kind in ("sac", "tqc") and getattr(policy.actor, "use_sde", False):
        raise ConversionError(
            f"{type(algo).__name__} with use_sde=True is not supported (its exploration noise is no layer); {HELP}"
        )
    return kind


@dataclass
class Spec:
    """What an algorithm exports: its kind, the module wrapping its networks, and the graph's names.

    Examples:
        >>> spec = policy_spec(DQN("MlpPolicy", "CartPole-v1"))
        >>> spec.input_names, spec.output_names
        (['obs'], ['q'])
    """

    kind: str
    module: nn.Module
    obs: list[ObsInput]
    input_names: list[str] = field(default_factory=list)
    output_names: list[str] = field(default_factory=list)


def policy_spec(algo: Any, kind: str | None = None) -> Spec:
    """The module to export for ``algo`` (its networks, reading the raw observation) and its names.

    Args:
        algo: an SB3 or sb3-contrib algorithm.
        kind: its kind, from ``algo_kind`` (found when None).

    Returns:
        The Spec.

    Examples:
        >>> policy_spec(DQN("MlpPolicy", "CartPole-v1")).output_names
        ['q']
    """
    kind = kind or algo_kind(algo)
    obs = obs_inputs(algo)
    keys = [o.key for o in obs]
    policy = algo.policy
    obs_names = [o.name for o in obs]
    if kind == "dqn":
        return Spec(kind, _QNet(algo.q_net, "q_net", keys), obs, obs_names, ["q"])
    if kind == "qrdqn":
        return Spec(kind, _QNet(algo.quantile_net, "quantile_net", keys), obs, obs_names, ["quantiles"])
    action = action_output(algo)
    if kind == "actor_critic":
        return Spec(kind, _ActorCritic(policy, keys), obs, obs_names, [action, "value"])
    if kind in ("sac", "tqc", "td3"):
        module = _OffPolicyActorCritic(policy, keys, squashed=kind != "td3")
        head = ["action_mean", "action_log_std"] if kind != "td3" else ["action"]
        critics = [f"q{i}" for i in range(len(policy.critic.q_networks))]
        return Spec(kind, module, obs, obs_names + ["actions"], head + critics)
    module = _RecurrentActorCritic(policy, keys)
    inputs = obs_names + ["h_pi", "c_pi"]
    outputs = [action, "value", "h_pi_out", "c_pi_out"]
    if module.has_vf_states:
        inputs += ["h_vf", "c_vf"]
        outputs += ["h_vf_out", "c_vf_out"]
    return Spec(kind, module, obs, inputs + ["episode_start"], outputs)


def action_output(algo: Any) -> str:
    """The name of a policy's action output: ``action_mean`` for a Box action space, else ``action_logits``.

    Args:
        algo: an SB3 or sb3-contrib algorithm.

    Returns:
        The output name.

    Examples:
        >>> action_output(PPO("MlpPolicy", "CartPole-v1"))
        'action_logits'
    """
    import gymnasium as gym

    return "action_mean" if isinstance(algo.action_space, gym.spaces.Box) else "action_logits"


# --------------------------------------------------------------------------
# load back
# --------------------------------------------------------------------------

_TARGETS = {
    "dqn": (("q_net", "q_net_target"),),
    "qrdqn": (("quantile_net", "quantile_net_target"),),
    "sac": (("critic", "critic_target"),),
    "tqc": (("critic", "critic_target"),),
    "td3": (("critic", "critic_target"), ("actor", "actor_target")),
}


def load_policy(algo: Any, path_or_model: Any, *, strict: bool = True, reset_optimizer: bool = True) -> list[str]:
    """Load an ONNX file into ``algo``'s policy and its target networks, carrying no training
    state (``converters.sb3.load_weights`` without ``continue_from``); returns what was loaded.

    Args:
        algo: the algorithm to load into.
        path_or_model: a path, an ``onnx.ModelProto`` or the ``Result`` of ``onnx_surgery.surgery``.
        strict: as in ``converters.torch.load_weights``.
        reset_optimizer: recreate every optimiser with a fresh state.

    Returns:
        The names of the policy's tensors that were loaded.

    Raises:
        ConversionError: a tensor that does not fit (nothing is assigned).

    Examples:
        >>> loaded = load_policy(new, "result.onnx")
    """
    kind = algo_kind(algo)
    loaded = ct.load_weights(policy_spec(algo, kind).module, path_or_model, strict=strict)
    sync_targets(algo, kind)
    if reset_optimizer:
        for holder in optimizer_holders(algo):
            _reset_optimizer(holder)
    return loaded


def sync_targets(algo: Any, kind: str | None = None) -> None:
    """Copy the online networks into their target networks (as SB3 does at a hard update).

    Args:
        algo: the algorithm.
        kind: its kind, from ``algo_kind`` (found when None).

    Examples:
        >>> sync_targets(dqn)   # dqn.q_net_target now equals dqn.q_net
    """
    policy = algo.policy
    for online, target in _TARGETS.get(kind or algo_kind(algo), ()):
        getattr(policy, target).load_state_dict(getattr(policy, online).state_dict())


def optimizer_holders(algo: Any) -> list[Any]:
    """The modules whose ``optimizer`` attribute trains the exported networks.

    Args:
        algo: the algorithm.

    Returns:
        The policy, and its actor and critic when they have optimisers of their own; each once.

    Examples:
        >>> len(optimizer_holders(SAC("MlpPolicy", "Pendulum-v1")))
        2
    """
    policy = algo.policy
    holders = [
        m
        for m in (policy, getattr(policy, "actor", None), getattr(policy, "critic", None))
        if m is not None and getattr(m, "optimizer", None) is not None
    ]
    return list({id(h): h for h in holders}.values())


def _reset_optimizer(holder: Any) -> None:
    opt = holder.optimizer
    groups = [dict(g) for g in opt.param_groups]
    for g in groups:
        g["params"] = list(g["params"])
    try:  # keep the constructor defaults too (SB3 passes e.g. eps=1e-5 for PPO)
        holder.optimizer = type(opt)(groups, **opt.defaults)
    except TypeError:  # an optimiser whose defaults are not all constructor arguments
        holder.optimizer = type(opt)(groups)
