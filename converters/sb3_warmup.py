"""The first updates after a surgery: levers of ``continue_from`` that hold part of an on-policy agent
still, or slow it, for its first N updates (issue 22 point 4).

A new agent starts with a fresh Adam, whose first steps move every weight by about the learning rate
whatever its gradient: a preserved function can be lost in one PPO update. Each lever is a keyword of
``converters.sb3.load_weights(new, result, continue_from=old, ...)``; 0 (the default) leaves it off:

``lr_warmup=N`` (with ``lr_warmup_scale``, default 0.1)
    the learning rate times ``lr_warmup_scale`` for the first N updates.
``freeze_copied=N``
    the positions the surgery copied from the old agent are held at their values for N updates
    (their gradients zeroed, so gradient clipping sees only what trains); new positions train.
``value_warmup=N``
    only the value function trains for N updates (every parameter the value network does not own
    skips the optimiser), so the advantages are the new critic's before the policy moves.

An update is one ``train()`` of PPO or A2C (PPO's ``n_epochs`` passes over one rollout), counted
by the agent's own ``_n_updates`` (PPO's early stop at ``target_kl`` ends an update early: it then
counts fewer). The levers are optimiser and gradient hooks on the live agent: they do nothing after
their N updates, and are not saved with it. PPO and A2C only (an off-policy agent's updates are not
rollouts)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from . import ConversionError
from . import _common as C
from . import sb3_policies as P

LEVERS = ("lr_warmup", "lr_warmup_scale", "freeze_copied", "value_warmup")
COUNTED = ("lr_warmup", "freeze_copied", "value_warmup")  # the levers that last N updates
DEFAULTS: dict[str, Any] = {"lr_warmup": 0, "lr_warmup_scale": 0.1, "freeze_copied": 0, "value_warmup": 0}


def check(algo: Any, levers: dict[str, Any]) -> dict[str, Any]:
    """The levers with their defaults filled in, or a one-line refusal (before anything is loaded).

    Args:
        algo: the new SB3 agent that ``continue_from`` loads into.
        levers: the lever keywords given to ``load_weights`` (any subset of ``LEVERS``).

    Returns:
        Every lever with its value: counts as ints, the scale as a number in (0, 1].

    Raises:
        ConversionError: a count that is not an int >= 0, a scale outside (0, 1], or a lever
            asked of an agent that is not PPO/A2C.

    Examples:
        >>> check(ppo, {"value_warmup": 1})
        {'lr_warmup': 0, 'lr_warmup_scale': 0.1, 'freeze_copied': 0, 'value_warmup': 1}
    """
    out = dict(DEFAULTS, **levers)
    for k in COUNTED:
        v = out[k]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ConversionError(f"continue_from: {k}= takes a number of updates (an int >= 0), got {v!r}")
        out[k] = int(v)
    scale = out["lr_warmup_scale"]
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale <= 1:
        raise ConversionError(f"continue_from: lr_warmup_scale= takes a number in (0, 1], got {scale!r}")
    if any(out[k] for k in COUNTED) and not _on_policy(algo):
        raise ConversionError(
            f"continue_from: lr_warmup, freeze_copied and value_warmup count PPO/A2C updates; "
            f"a {type(algo).__name__} has none"
        )
    return out


def _on_policy(algo: Any) -> bool:
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

    return isinstance(algo, OnPolicyAlgorithm)


@dataclass
class Hold:
    """Parameters held still, wholly (they skip the optimiser) or at masked positions (their values
    restored after each step), while a lever is on.

    Examples:
        >>> hold = policy_only(ppo)  # the policy's parameters, held whole
        >>> len(hold.masked)
        0
    """

    whole: list[torch.nn.Parameter] = field(default_factory=list)
    masked: list[tuple[torch.nn.Parameter, torch.Tensor, torch.Tensor]] = field(default_factory=list)


class Warmup:
    """The hooks of the levers on one agent's optimiser, for the first updates after the load.

    An update is one call of the agent's ``train()`` (``n_epochs`` optimiser epochs), counted from
    the agent's ``_n_updates`` at install time; once every lever's count has passed, the hooks do
    nothing (torch will not remove a hook while its hooks run).

    Examples:
        >>> Warmup(ppo, check(ppo, {"lr_warmup": 2}), Hold(), Hold()).on("lr_warmup")
        True
    """

    def __init__(self, algo: Any, levers: dict[str, Any], freeze: Hold, value_hold: Hold) -> None:
        self.algo = algo
        self.start = int(getattr(algo, "_n_updates", 0))
        self.epochs = int(getattr(algo, "n_epochs", 1))
        self.levers = levers
        self.freeze, self.value_hold = freeze, value_hold
        self.saved_lr: list[float] = []
        opt = algo.policy.optimizer
        self.handles: list[Any] = [opt.register_step_pre_hook(self._pre), opt.register_step_post_hook(self._post)]
        for hold, lever in ((freeze, "freeze_copied"), (value_hold, "value_warmup")):
            for p in hold.whole:
                self.handles.append(p.register_hook(self._zero_grad(lever, None)))
            for p, mask, _ in hold.masked:
                self.handles.append(p.register_hook(self._zero_grad(lever, mask)))

    def updates_done(self) -> int:
        return (int(self.algo._n_updates) - self.start) // self.epochs

    def on(self, lever: str) -> bool:
        return self.updates_done() < self.levers[lever]

    def _zero_grad(self, lever: str, mask: torch.Tensor | None):
        def hook(g: torch.Tensor) -> torch.Tensor:
            if not self.on(lever):
                return g
            return torch.zeros_like(g) if mask is None else g.masked_fill(mask, 0.0)

        return hook

    def _holds(self) -> list[Hold]:
        return [h for h, lever in ((self.freeze, "freeze_copied"), (self.value_hold, "value_warmup")) if self.on(lever)]

    def _pre(self, opt: torch.optim.Optimizer, args: Any, kwargs: Any) -> None:
        self.saved_lr = []
        if not any(self.on(k) for k in COUNTED):
            return  # every lever is over (torch refuses to drop a hook while it runs its hooks)
        for hold in self._holds():
            for p in hold.whole:
                p.grad = None  # Adam skips it: no step, its moments untouched
        self.saved_lr = [g["lr"] for g in opt.param_groups]
        if self.on("lr_warmup"):
            for g in opt.param_groups:
                g["lr"] = g["lr"] * self.levers["lr_warmup_scale"]

    def _post(self, opt: torch.optim.Optimizer, args: Any, kwargs: Any) -> None:
        for g, lr in zip(opt.param_groups, self.saved_lr):
            g["lr"] = lr
        with torch.no_grad():
            for hold in self._holds():
                for p, mask, value in hold.masked:
                    p[mask] = value[mask]


def copied_masks(algo: Any, result: Any) -> Hold:
    """Each exported parameter's positions the surgery copied from the old model (its plan's
    sources), as torch masks with the values to hold them at.

    Args:
        algo: the new SB3 agent, its weights already loaded from ``result``.
        result: the ``Result`` of ``onnx_surgery.surgery`` (its plan says what was copied).

    Returns:
        A Hold of masked parameters: a mask is True where the plan copied the position.

    Examples:
        >>> hold = copied_masks(ppo, result)
        >>> sorted(m.dtype for _, m, _ in hold.masked)[0]
        torch.bool
    """
    from onnx_surgery.remap import sources

    module = P.policy_spec(algo, P.algo_kind(algo)).module
    params = dict(module.named_parameters())
    srcs = sources(result.plan)
    hold = Hold()
    for e in C.read_param_map(result.model, "torch"):
        p, init = params.get(e["param"]), e.get("initializer")
        src = srcs.get(init) if init else None
        if p is None or src is None:
            continue
        mask = np.asarray(C.from_onnx(e, src.copied().astype(np.float32)), dtype=np.float32) > 0.5
        if mask.any():
            m = torch.as_tensor(mask.reshape(tuple(p.shape)), device=p.device)
            hold.masked.append((p, m, p.detach().clone()))
    return hold


def policy_only(algo: Any) -> Hold:
    """Every parameter of the optimiser the value function does not own (the policy's network, its
    action head, log_std; a features extractor it shares with the policy).

    Args:
        algo: a PPO or A2C agent.

    Returns:
        A Hold of whole parameters, for ``value_warmup``.

    Examples:
        >>> len(policy_only(ppo).whole) > 0
        True
    """
    pol = algo.policy
    value = {id(p) for m in (pol.mlp_extractor.value_net, pol.value_net) for p in m.parameters()}
    if not getattr(pol, "share_features_extractor", True):
        value |= {id(p) for p in pol.vf_features_extractor.parameters()}
    return Hold(whole=[p for g in pol.optimizer.param_groups for p in g["params"] if id(p) not in value])


def install(algo: Any, result: Any, levers: dict[str, Any]) -> dict | None:
    """Put the levers asked for on ``algo`` (after its weights are loaded); what was put, or None.

    Args:
        algo: the new PPO/A2C agent, its weights loaded.
        result: the ``Result`` of the surgery (``freeze_copied`` reads its plan).
        levers: the checked levers (``check``).

    Returns:
        Per lever put, its updates and what it holds (``continue_from``'s report), or None when
        no lever is on.

    Examples:
        >>> install(ppo, result, check(ppo, {"value_warmup": 1}))["value_warmup"]["updates"]
        1
    """
    if not any(levers[k] for k in COUNTED):
        return None
    freeze = copied_masks(algo, result) if levers["freeze_copied"] else Hold()
    value_hold = policy_only(algo) if levers["value_warmup"] else Hold()
    Warmup(algo, levers, freeze, value_hold)
    out: dict[str, Any] = {}
    if levers["lr_warmup"]:
        out["lr_warmup"] = {"updates": levers["lr_warmup"], "scale": float(levers["lr_warmup_scale"])}
    if levers["freeze_copied"]:
        out["freeze_copied"] = {
            "updates": levers["freeze_copied"],
            "positions": int(sum(int(m.sum()) for _, m, _ in freeze.masked)),
        }
    if levers["value_warmup"]:
        out["value_warmup"] = {"updates": levers["value_warmup"], "held": int(sum(p.numel() for p in value_hold.whole))}
    return out
