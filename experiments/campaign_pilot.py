"""The pilot that fixes the campaign's threshold before the campaign runs (issue 22), on a seed the
campaign never uses (99), cached apart under ``<results>/runs/campaign@pilot/``:

    python -m experiments.campaign_pilot

The rule, fixed before the pilot ran: the base trained from zero for its budget; every stage's
architecture from zero for one update (a fresh agent's greedy return on 10 episodes is noisy). The
threshold is the base's greedy return at the end of its budget (the mean of its last three points)
minus MARGIN, raised if need be to MARGIN above the best greedy point any pilot agent from zero had
within its first update (so that scratch does not pass it by chance at once), rounded down to 10."""
from __future__ import annotations

import math
import sys

import numpy as np

from .campaign_env import STAGES, Task, budget_for, build_ppo, train, train_seed
from .common import read_json, results_root, write_json

PILOT_SEED = 99
PILOT_TAG = "@pilot"
MARGIN = 25.0


def fresh_file(stage: int):
    return results_root() / "runs" / f"campaign{PILOT_TAG}" / f"fresh-stage{stage}-seed{PILOT_SEED}.json"


def run_fresh(stage: int) -> dict:
    """Stage ``stage``'s architecture from zero, one update, greedy before and after it."""
    p = fresh_file(stage)
    if p.exists():
        return read_json(p)
    budget = budget_for(False)
    model = build_ppo(STAGES[stage], budget, train_seed(PILOT_SEED, stage))
    r = dict(stage=stage, seed=PILOT_SEED, **train(model, STAGES[stage], budget, 1))
    write_json(p, r)
    return r


def threshold(base: dict, fresh: list[dict]) -> tuple[float, dict]:
    """The rule of the module doc; returns the threshold and the numbers it came from."""
    g = [float(np.mean(x)) for x in base["eval_returns"]]
    end = float(np.mean(g[-3:]))
    early = [float(np.mean(x)) for r in [base, *fresh] for x in r["eval_returns"][:2]]
    t = max(end - MARGIN, max(early) + MARGIN)
    return float(math.floor(t / 10) * 10), {"base_end": end, "best_first_update": max(early), "margin": MARGIN}


def main() -> int:
    from .campaign import run_file, run_task

    base_task = Task("surgery", 0, PILOT_SEED)
    if not run_file(base_task, PILOT_TAG).exists():
        run_task(base_task, False, PILOT_TAG)
    base = read_json(run_file(base_task, PILOT_TAG))
    if base.get("status") != "ok":
        print(base.get("traceback"), file=sys.stderr)
        return 1
    fresh = [run_fresh(k) for k in range(1, len(STAGES))]
    t, why = threshold(base, fresh)
    print(f"threshold {t:g} ({why})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
