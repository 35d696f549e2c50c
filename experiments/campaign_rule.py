"""The campaign's rule for the first updates after a surgery (issue 22 point 4), fixed before any
lever ran: what counts as a collapse, the score a lever is ranked by, and how one is chosen.

- **collapse**: the worst greedy point in the first 10% of the stage's budget (and at least through
  its first update: the policy only moves at an update) is more than 10% of |before| below
  ``before``, the greedy return of the agent before its surgery. With a negative return the margin is
  still 10% of its size: before -170 allows down to -187.
- **score** of a run over its stage: the greedy area (the mean of its greedy points, before the first
  update and after each) plus the length-weighted training return (each training episode's return
  weighted by its length, so that many short crashing episodes do not outweigh the long ones).
- **choice**: on the tuning cases (stages 1-2, seeds 0-1) every lever is a branch from the chain's
  pre-surgery agent with the chain's own init and env seeds, paired with the chain's run (the default:
  the preserving surgery, a fresh optimiser). Levers are ranked by fewest collapses, then by the
  highest mean paired score difference; the first is confirmed on stages 3-5, seeds 2-4.
- **pays** (the default changes only then): on the confirmation cases the lever collapses fewer times
  than the default and its mean paired score difference is not negative, or as often and the 95%
  interval of that difference is above zero."""
from __future__ import annotations

import numpy as np

from .common import mean_ci

WORST_DROP_GOAL = 0.10         # no stage's worst point more than 10% below its pre-surgery return


def greedy(r: dict) -> np.ndarray:
    return np.asarray([np.mean(x) for x in r["eval_returns"]])


def worst_early(r: dict, budget: dict) -> float:
    """The worst greedy point in the first 10% of the stage's budget, and at least through the first
    update: the policy only moves at an update, so before it the worst is the just-after point."""
    horizon = max(0.1 * budget["stage_updates"], 1) * budget["n_envs"] * budget["n_steps"]
    g = greedy(r)
    return float(g[np.asarray(r["eval_steps"]) <= horizon].min())


def too_low(worst: float, before: float) -> bool:
    return worst < before - WORST_DROP_GOAL * abs(before)


def collapsed(r: dict, budget: dict) -> bool:
    return too_low(worst_early(r, budget), float(np.mean(r["pre_eval"])))


def train_weighted(r: dict) -> float:
    """The training episodes' mean return, each weighted by its length."""
    ret, length = np.asarray(r["train_returns"], float), np.asarray(r.get("train_lengths", []), float)
    if not len(ret) or len(length) != len(ret):
        return float("nan")
    return float(np.sum(ret * length) / np.sum(length))


def score(r: dict) -> float:
    return float(greedy(r).mean()) + train_weighted(r)


def cases(runs: dict, variant: str, stages, seeds) -> list[tuple[dict, dict]]:
    """(the chain's run, the variant's run) for every stage and seed where both ran."""
    out = []
    for k in stages:
        for s in seeds:
            a, b = runs.get((k, "surgery"), {}).get(s), runs.get((k, variant), {}).get(s)
            if a is not None and b is not None:
                out.append((a, b))
    return out


def summary(pairs: list[tuple[dict, dict]], budget: dict) -> dict:
    """A lever's numbers on its cases, against the default's on the same ones."""
    d = [score(b) - score(a) for a, b in pairs]
    m, h, _ = mean_ci(d) if d else (float("nan"), float("nan"), 0)
    return {"n": len(pairs), "collapses": sum(collapsed(b, budget) for _, b in pairs),
            "default_collapses": sum(collapsed(a, budget) for a, _ in pairs),
            "drop": [worst_early(b, budget) - float(np.mean(b["pre_eval"])) for _, b in pairs],
            # over the whole stage: a lever that holds the policy for the first update (value_warmup)
            # cannot fall inside the window; this says whether it fell after it
            "drop_all": [float(greedy(b).min()) - float(np.mean(b["pre_eval"])) for _, b in pairs],
            "area": [float(greedy(b).mean()) for _, b in pairs], "train": [train_weighted(b) for _, b in pairs],
            "d_score": d, "d_mean": m, "d_half": h}


def rank(summaries: dict[str, dict]) -> list[str]:
    """The levers, best first: fewest collapses, then the highest mean paired score difference."""
    return sorted(summaries, key=lambda n: (summaries[n]["collapses"], -summaries[n]["d_mean"]))


def pays(s: dict) -> bool:
    if s["collapses"] < s["default_collapses"]:
        return s["d_mean"] >= 0
    return s["collapses"] == s["default_collapses"] and s["d_mean"] - s["d_half"] > 0
