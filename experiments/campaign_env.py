"""The campaign's agent and world (issue 22): LunarLander-v3 stages, PPO with the RL Zoo's settings,
greedy evaluation on fixed episodes and training one PPO update at a time."""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from .rl import EVAL_SEED, LUNAR_OBS

# The engine commands, as LunarLander's continuous mode takes them ([main, lateral]): the first four
# are exactly the discrete game's actions (full power, the same physics and fuel costs), the last two
# fire the main engine and a side engine at once, which the discrete game cannot.
COMMANDS = {"noop": (-1.0, 0.0), "fire_left": (-1.0, -1.0), "fire_main": (1.0, 0.0), "fire_right": (-1.0, 1.0),
            "main_left": (1.0, -1.0), "main_right": (1.0, 1.0)}
PREV_UNITS = [f"prev_{a}" for a in COMMANDS]


@dataclass(frozen=True)
class Stage:
    """One architecture of the campaign: what the agent sees, what it can do, its networks."""

    name: str
    change: str                      # why the agent changed (the surgery into this stage)
    obs: tuple[int, ...]             # indices of LunarLander's 8 observations the agent sees
    actions: tuple[str, ...]         # the COMMANDS the agent can give, in its own order
    net_arch: tuple[int, ...]        # pi and vf hidden layers (separate networks, Tanh)
    prev_action: bool = False        # the previous command, one-hot over all the COMMANDS

    def obs_units(self) -> list[str]:
        return [LUNAR_OBS[i] for i in self.obs] + (PREV_UNITS if self.prev_action else [])

    def action_units(self) -> list[str]:
        return list(self.actions)


ALL_OBS = tuple(range(8))
FOUR = ("noop", "fire_left", "fire_main", "fire_right")
SIX = tuple(COMMANDS)
STAGES = [
    Stage("base", "trained from zero: no leg contacts, the discrete game's four actions", tuple(range(6)), FOUR,
          (64, 64)),
    Stage("legs", "observations added: the two leg contacts", ALL_OBS, FOUR, (64, 64)),
    Stage("combo", "actions added: main engine and a side engine at once (left, right)", ALL_OBS, SIX, (64, 64)),
    Stage("wide", "the networks widened: 64 -> 128 units per layer", ALL_OBS, SIX, (128, 128)),
    Stage("deep", "a layer added: 128-128 -> 128-128-128", ALL_OBS, SIX, (128, 128, 128)),
    Stage("prev", "a new sensor: the previous engine command, one-hot", ALL_OBS, SIX, (128, 128, 128),
          prev_action=True),
]


class StageEnv(gym.Wrapper):
    """LunarLander (continuous mode) as one stage's agent sees it: a subset of the observations (plus,
    in the last stage, the previous command one-hot) and a Discrete choice among its COMMANDS."""

    def __init__(self, env: gym.Env, stage: Stage):
        super().__init__(env)
        self.stage = stage
        self.idx = np.asarray(stage.obs, dtype=np.int64)
        box = env.observation_space
        low, high = box.low[self.idx], box.high[self.idx]
        if stage.prev_action:
            low = np.concatenate([low, np.zeros(len(COMMANDS), np.float32)])
            high = np.concatenate([high, np.ones(len(COMMANDS), np.float32)])
        self.observation_space = gym.spaces.Box(low=low, high=high, dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(stage.actions))
        self.names = list(COMMANDS)
        self.prev = 0    # "noop" before the first step

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        out = obs[self.idx].astype(np.float32)
        if self.stage.prev_action:
            out = np.concatenate([out, np.eye(len(COMMANDS), dtype=np.float32)[self.prev]])
        return out

    def reset(self, **kw: Any):
        obs, info = self.env.reset(**kw)
        self.prev = 0
        return self._obs(obs), info

    def step(self, action: Any):
        name = self.stage.actions[int(action)]
        self.prev = self.names.index(name)
        obs, r, term, trunc, info = self.env.step(np.asarray(COMMANDS[name], dtype=np.float32))
        return self._obs(obs), r, term, trunc, info


def make_env(stage: Stage) -> gym.Env:
    return StageEnv(gym.make("LunarLander-v3", continuous=True), stage)


@dataclass(frozen=True)
class Budget:
    """The campaign's budget, in PPO updates (one update = n_envs x n_steps environment steps)."""

    n_envs: int = 16
    n_steps: int = 1024
    batch_size: int = 256
    base_updates: int = 18          # stage 0 from zero: 294,912 steps
    stage_updates: int = 4          # after each surgery: 65,536 steps (the first campaign ran 2: runs/campaign@2u)
    branch_updates: int = 1         # naive and keep, from the chain's pre-surgery agent: 16,384 steps
    # scratch after each change: to the threshold or 2x the stage's budget (3x was planned; cut because
    # the machine gave the campaign under half a core at the start, see RESULTS.md)
    scratch_cap_updates: int = 8
    n_eval: int = 10                # greedy episodes on env seeds EVAL_SEED + i
    # greedy return every stage must reach, fixed before the campaign by experiments/campaign_pilot.py
    # (seed 99, not a campaign seed; its rule is in that module's doc): the pilot base ended at -162,
    # a pilot agent from zero reached -115 within its first update, so -115 + 25 -> -90
    threshold: float = -90.0
    hp: dict = field(default_factory=lambda: dict(
        n_epochs=4, gae_lambda=0.98, gamma=0.999, ent_coef=0.01))

    @property
    def rollout(self) -> int:
        return self.n_envs * self.n_steps

    def campaign_updates(self) -> int:
        return self.base_updates + self.stage_updates * (len(STAGES) - 1)


class Task(NamedTuple):
    variant: str
    stage: int      # rerun: the last stage (its architecture)
    seed: int

    def deps(self) -> list[Task]:
        """The chain's agent this run starts from (first) and, for keep, the chain's run at its own
        stage (keep's run is that run when both surgeries make the same weights)."""
        if (self.variant in ("surgery", "naive", "keep") or is_lever(self.variant)) and self.stage > 0:
            return [Task("surgery", self.stage - 1, self.seed)] + (
                [Task("surgery", self.stage, self.seed)] if self.variant == "keep" else [])
        return []


def tasks_for(seeds: list[int]) -> list[Task]:
    last = len(STAGES) - 1
    out = []
    for s in seeds:
        out += [Task("surgery", k, s) for k in range(last + 1)]
        out += [Task(v, k, s) for k in range(1, last + 1) for v in ("naive", "keep")]
        out += [Task("scratch", k, s) for k in range(1, last)]   # stage 0's is the base, the last's the rerun
        out.append(Task("rerun", last, s))
    return out


# Point 4 of issue 22: the levers of continue_from tried against the chain's own first updates (the
# default surgery, plain load), each a branch from the chain's pre-surgery agent for the stage's budget;
# tuned on TUNE, the one the rule chooses (experiments/campaign_levers.py) confirmed on CONFIRM.
LEVERS: dict[str, dict[str, Any]] = {
    "optimizer": {"optimizer": True},                           # Adam's moments carried through the plan
    "lr_warmup": {"lr_warmup": 1, "lr_warmup_scale": 0.1},      # a tenth of the rate for the first update
    "freeze": {"freeze_copied": 1},                             # the copied positions held for one update
    "value_warmup": {"value_warmup": 1},                        # only the critic trains in the first update
}
LEVER_PREFIX = "lever-"


def is_lever(variant: str) -> bool:
    return variant.startswith(LEVER_PREFIX)


def lever_kwargs(variant: str) -> dict[str, Any]:
    return LEVERS[variant[len(LEVER_PREFIX):]]


@dataclass(frozen=True)
class Split:
    """The stages and seeds the levers are tuned on, and the ones the choice is confirmed on."""

    tune_stages: tuple[int, ...] = (1, 2)
    tune_seeds: tuple[int, ...] = (0, 1)
    confirm_stages: tuple[int, ...] = (3, 4, 5)
    confirm_seeds: tuple[int, ...] = (2, 3, 4)


def split_for(smoke: bool) -> Split:
    # the smoke budget has one seed: both halves on it (every code path once, nothing to conclude)
    return Split(tune_seeds=(0,), confirm_seeds=(0,)) if smoke else Split()


def tuning_tasks(split: Split, seeds: list[int]) -> list[Task]:
    return [Task(LEVER_PREFIX + name, k, s) for s in split.tune_seeds if s in seeds
            for k in split.tune_stages for name in LEVERS]


def confirm_tasks(split: Split, seeds: list[int], name: str) -> list[Task]:
    return [Task(LEVER_PREFIX + name, k, s) for s in split.confirm_seeds if s in seeds for k in split.confirm_stages]


COMMON = ("n_envs", "n_steps", "batch_size", "n_eval", "hp")


def relevant(variant: str, stage: int) -> tuple[str, ...]:
    """The Budget fields a run depends on: a cached run stays valid when only the others change."""
    if variant == "scratch":
        return COMMON + ("scratch_cap_updates", "threshold")
    if variant == "surgery" and stage == 0:
        return COMMON + ("base_updates",)
    return COMMON + ("base_updates", "stage_updates") + (("branch_updates",) if variant in ("naive", "keep") else ())


def same_budget(r: dict, budget: Budget) -> bool:
    """Whether the cached run ``r`` ran with what ``budget`` says for its variant and stage."""
    mine, theirs = dataclasses.asdict(budget), r.get("budget") or {}
    if is_lever(r["variant"]) and r.get("lever") != lever_kwargs(r["variant"]):
        return False
    return all(theirs.get(f) == mine[f] for f in relevant(r["variant"], r["stage"]))


SMOKE_TAG = "@smoke"


def budget_for(smoke: bool) -> Budget:
    if not smoke:
        return Budget()
    # every code path once: PPO updates of 128 steps, 3 greedy episodes
    return Budget(n_envs=2, n_steps=64, batch_size=64, base_updates=2, stage_updates=1, branch_updates=1,
                  scratch_cap_updates=2, n_eval=3)


def train_seed(seed: int, stage_index: int) -> int:
    """Every variant at one stage of one seed draws the same new-model init and env seeds."""
    return 1000 * stage_index + seed


def build_ppo(stage: Stage, budget: Budget, seed: int):
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    venv = make_vec_env(lambda: make_env(stage), n_envs=budget.n_envs, seed=seed)
    arch = list(stage.net_arch)
    return PPO("MlpPolicy", venv, n_steps=budget.n_steps, batch_size=budget.batch_size, seed=seed,
               device="cpu", verbose=0, policy_kwargs=dict(net_arch=dict(pi=arch, vf=arch)), **budget.hp)


def greedy_eval(model, stage: Stage, n: int) -> list[float]:
    """Deterministic returns on episodes seeded EVAL_SEED + i, side by side (one batched forward)."""
    envs = [make_env(stage) for _ in range(n)]
    obs = [e.reset(seed=EVAL_SEED + i)[0] for i, e in enumerate(envs)]
    returns = [0.0] * n
    alive = set(range(n))
    while alive:
        acts, _ = model.predict(np.stack(obs), deterministic=True)
        for i in list(alive):
            obs[i], r, term, trunc, _ = envs[i].step(int(acts[i]))
            returns[i] += float(r)
            if term or trunc:
                alive.discard(i)
    return returns


class Episodes(BaseCallback):
    """Records the return of every finished training episode (steps count from the model's start)."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[int] = []
        self.returns: list[float] = []
        self.lengths: list[int] = []

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            if "episode" in info:
                self.steps.append(int(self.num_timesteps))
                self.returns.append(float(info["episode"]["r"]))
                self.lengths.append(int(info["episode"]["l"]))
        return True


def train(model, stage: Stage, budget: Budget, updates: int, stop_at: float | None = None) -> dict:
    """Train ``updates`` PPO updates, evaluating greedily before the first and after each one (the
    policy only changes at an update, so nothing between two updates is worth evaluating).
    ``stop_at``: stop after the first evaluation at or above it (scratch to the threshold)."""
    t0, c0 = time.time(), time.process_time()
    rec = Episodes()
    steps, evals = [0], [greedy_eval(model, stage, budget.n_eval)]
    for _ in range(updates):
        if stop_at is not None and np.mean(evals[-1]) >= stop_at:
            break
        model.learn(budget.rollout, callback=rec, reset_num_timesteps=False, progress_bar=False)
        steps.append(steps[-1] + budget.rollout)
        evals.append(greedy_eval(model, stage, budget.n_eval))
    # every stage's model is a new one: its num_timesteps count from this call's start
    return {"eval_steps": steps, "eval_returns": evals, "train_steps": rec.steps, "train_returns": rec.returns,
            "train_lengths": rec.lengths,
            "seconds": time.time() - t0, "cpu_seconds": time.process_time() - c0}


def naive_load(old, new) -> dict:
    """What users do today: copy every state_dict entry whose name and shape are unchanged."""
    from .rl import naive_shape_match

    return naive_shape_match(old, new)
