"""The surgery campaign (issue 22): one PPO agent on LunarLander carried through five changes by
onnx-surgery, against the naive load, the paper's keep, scratch after every change and one rerun.

    python -m experiments.campaign                 # 5 seeds, 2 worker processes
    python -m experiments.campaign --smoke         # a tiny budget, cached apart (@smoke)
    python -m experiments.campaign --report-only   # the plot and RESULTS.md from the cache

One JSON per (stage, variant, seed) under ``<results>/runs/campaign[@smoke]/stage<k>-<name>/<variant>/``
(``ONNX_SURGERY_EXPERIMENTS_RESULTS`` moves the tree); a finished run is never run again, so an
interrupted campaign resumes. The chain's agents are saved under ``<results>/models/`` (not committed);
one a later run needs that is missing is trained again (PPO on one CPU thread is deterministic)."""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np

from .campaign_env import (
    SMOKE_TAG,
    STAGES,
    Task,
    budget_for,
    build_ppo,
    confirm_tasks,
    is_lever,
    lever_kwargs,
    naive_load,
    same_budget,
    split_for,
    tasks_for,
    train,
    train_seed,
    tuning_tasks,
)
from .campaign_levers import chosen
from .campaign_report import load
from .common import read_json, results_root, write_json

VARIANTS = ("surgery", "naive", "keep", "scratch", "rerun")
DEFAULT_SEEDS = 5


def stage_dir(k: int) -> str:
    return f"stage{k}-{STAGES[k].name}"


def run_file(task: Task, tag: str) -> Path:
    return (results_root() / "runs" / f"campaign{tag}" / stage_dir(task.stage) / task.variant
            / f"seed{task.seed}.json")


def model_file(task: Task, tag: str) -> Path:
    return results_root() / "models" / f"campaign{tag}" / f"seed{task.seed}" / f"{stage_dir(task.stage)}.zip"


def cached(task: Task, tag: str, budget) -> dict | None:
    p = run_file(task, tag)
    if not p.exists():
        return None
    try:
        r = read_json(p)
    except Exception:
        return None
    return r if r.get("status") == "ok" and same_budget(r, budget) else None


def to_run(tasks: list[Task], tag: str, budget) -> list[Task]:
    """The tasks without a finished run, and the chain runs whose saved agent a task to run needs."""
    todo = {t for t in tasks if cached(t, tag, budget) is None}
    frontier = list(todo)
    while frontier:
        for d in frontier.pop().deps():
            if d not in todo and not model_file(d, tag).exists():
                todo.add(d)
                frontier.append(d)
    return [t for t in tasks if t in todo] + [d for d in todo if d not in tasks]


# ------------------------------------------------------------------ one run


def _export(algo, stage):
    from onnx_surgery.converters import sb3

    return sb3.export(algo, None, obs_units=stage.obs_units(), action_units=stage.action_units(), dynamo=False)


def _verification(res) -> dict:
    v = res.verification
    return {"preserved": bool(v.preserved), "max_abs_diff": float(v.max_abs_diff),
            "expected_preserve": bool(v.expected_preserved)}


def prepare(task: Task, budget, tag: str):
    """The agent a run starts from, and what its JSON records about how it was made."""
    from stable_baselines3 import PPO

    import onnx_surgery
    from onnx_surgery.converters import sb3

    stage = STAGES[task.stage]
    new = build_ppo(stage, budget, train_seed(task.seed, task.stage))
    if not task.deps():
        return new, {}
    parent = task.deps()[0]
    old = PPO.load(model_file(parent, tag), device="cpu")
    info = {"pre_eval": read_json(run_file(parent, tag))["eval_returns"][-1]}
    if task.variant == "naive":
        info["naive"] = naive_load(old, new)
        return new, info
    # the README's API: export both agents with unit ids, surgery, load the result back
    old_m, new_m = _export(old, STAGES[parent.stage]), _export(new, stage)
    res = onnx_surgery.surgery(old_m, new_m, init="keep" if task.variant == "keep" else "preserve")
    if is_lever(task.variant):  # the chain's surgery, then continue_from with one lever on
        info["lever"] = lever_kwargs(task.variant)
        done = sb3.load_weights(new, res, continue_from=old, **info["lever"])
        info["carried"] = {k: v for k, v in done.items() if k in ("optimizer", "warmup")}
    else:
        sb3.load_weights(new, res)
    info["surgery"] = _verification(res)
    if task.variant == "keep":
        # the same weights as the chain's surgery, the same init and env seeds: the same run
        # (PPO on one CPU thread is deterministic), so it is not run again
        info["same_as_surgery"] = _same_weights(res.model, onnx_surgery.surgery(old_m, new_m).model)
    return new, info


def _same_weights(a, b) -> bool:
    from onnx import numpy_helper

    wa = {t.name: numpy_helper.to_array(t) for t in a.graph.initializer}
    wb = {t.name: numpy_helper.to_array(t) for t in b.graph.initializer}
    return wa.keys() == wb.keys() and all(np.array_equal(wa[k], wb[k]) for k in wa)


def _prefix(r: dict, updates: int, rollout: int) -> dict:
    """The first ``updates`` updates of a run's curves."""
    n = rollout * updates
    return {"eval_steps": r["eval_steps"][:updates + 1], "eval_returns": r["eval_returns"][:updates + 1],
            "train_steps": [s for s in r["train_steps"] if s <= n],
            "train_returns": [x for s, x in zip(r["train_steps"], r["train_returns"]) if s <= n],
            "train_lengths": [x for s, x in zip(r["train_steps"], r.get("train_lengths", [])) if s <= n],
            "seconds": 0.0, "cpu_seconds": 0.0}


def run_task(task: Task, smoke: bool, tag: str) -> dict:
    """Run one task and cache its JSON (status ``error`` with the traceback when it fails)."""
    budget = budget_for(smoke)
    base = {"variant": task.variant, "stage": task.stage, "stage_name": STAGES[task.stage].name,
            "seed": task.seed, "budget": dataclasses.asdict(budget)}
    t0 = time.time()
    try:
        model, info = prepare(task, budget, tag)
        if task.variant == "surgery" or is_lever(task.variant):
            updates = budget.base_updates if task.stage == 0 else budget.stage_updates
        elif task.variant in ("naive", "keep"):
            updates = budget.branch_updates
        elif task.variant == "rerun":
            updates = budget.campaign_updates()
        else:
            updates = budget.scratch_cap_updates
        stop = budget.threshold if task.variant == "scratch" else None
        if info.get("same_as_surgery"):
            curves = _prefix(read_json(run_file(task.deps()[1], tag)), updates, budget.rollout)
        else:
            curves = train(model, STAGES[task.stage], budget, updates, stop_at=stop)
        r = dict(base, status="ok", **info, **curves)
        if task.variant == "surgery":
            path = model_file(task, tag)
            path.parent.mkdir(parents=True, exist_ok=True)
            model.save(path)
    except Exception as e:
        r = dict(base, status="error", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    r["wall_seconds"] = time.time() - t0
    write_json(run_file(task, tag), r)
    return r


# ------------------------------------------------------------------ the scheduler

# the chain is the critical path; the levers (point 4) and the short branches next; the long rerun
# fills idle workers
PRIORITY = {"surgery": 0, "lever": 1, "naive": 2, "keep": 2, "scratch": 3, "rerun": 4}


def priority(t: Task) -> tuple[int, int, int]:
    return (PRIORITY["lever" if is_lever(t.variant) else t.variant], t.stage, t.seed)


def run_campaign(seeds: list[int], smoke: bool, jobs: int, log: Callable[[str], None] = print,
                 tasks: list[Task] | None = None,
                 then: Callable[[], list[Task]] | None = None) -> list[dict]:
    """Run every task not cached (``tasks``, by default the campaign's), ``jobs`` at a time, each once
    its parent agent exists. ``then``: asked after each finished run for more tasks (the levers'
    confirmation, once their tuning is done); what it gives once is added once."""
    tag = SMOKE_TAG if smoke else ""
    budget = budget_for(smoke)
    todo = to_run(tasks_for(seeds) if tasks is None else tasks, tag, budget)
    log(f"{len(todo)} runs to do" if todo else "all runs cached")
    todo = list(todo)
    pending, results = list(todo), []
    done: set[Task] = set()
    failed: set[Task] = set()

    def ready(t: Task) -> bool:
        return all(d in done or (d not in todo and model_file(d, tag).exists()) for d in t.deps())

    def finished(t: Task, r: dict) -> None:
        (done if r["status"] == "ok" else failed).add(t)
        results.append(r)
        more = [m for m in (then() if then else []) if m not in todo and m not in done]
        if more:
            new = to_run(more, tag, budget)
            todo.extend(x for x in new if x not in todo)
            pending.extend(x for x in new if x not in pending and x not in done)
            log(f"{len(new)} runs added")
        curve = r.get("eval_returns") or [[float("nan")]]
        last = sum(curve[-1]) / len(curve[-1])
        log(f"{stage_dir(t.stage)}/{t.variant}/seed{t.seed} {r['status']} {r['wall_seconds']:.0f}s "
            f"greedy {last:.1f}" + (f" {r.get('error')}" if r["status"] != "ok" else ""))

    def next_ready() -> Task | None:
        for t in sorted(pending, key=priority):
            if ready(t):
                pending.remove(t)
                return t
        return None

    if jobs <= 1:
        while (t := next_ready()) is not None:
            finished(t, run_task(t, smoke, tag))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            running: dict[Future, Task] = {}
            while True:
                while len(running) < jobs and (t := next_ready()) is not None:
                    running[pool.submit(run_task, t, smoke, tag)] = t
                if not running:
                    break
                for f in wait(running, return_when=FIRST_COMPLETED).done:
                    finished(running.pop(f), f.result())
    blocked = [t for t in pending]
    if blocked:
        log(f"{len(blocked)} runs not started: an earlier run they need failed")
    return results


def campaign_tasks(seeds: list[int], smoke: bool) -> list[Task]:
    """The campaign's runs, the levers' tuning runs (point 4), and scratch at the last stage capped like
    the others (the rerun's first updates, the same run: it measures the last stage's scratch when the
    session's machine time cannot hold the whole rerun)."""
    last = len(STAGES) - 1
    return tasks_for(seeds) + tuning_tasks(split_for(smoke), seeds) + [Task("scratch", last, s) for s in seeds]


def confirm_when_tuned(seeds: list[int], smoke: bool) -> Callable[[], list[Task]]:
    """For run_campaign's ``then``: the chosen lever's confirmation runs, once its tuning is done."""
    tag, split = (SMOKE_TAG if smoke else ""), split_for(smoke)
    budget = dataclasses.asdict(budget_for(smoke))
    given: list[Task] = []

    def more() -> list[Task]:
        if given:
            return []
        name = chosen(load(tag), budget, split)
        if name is not None:
            given.extend(confirm_tasks(split, seeds, name))
        return list(given)

    return more


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.campaign", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=DEFAULT_SEEDS)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--smoke", action="store_true", help="a tiny budget, cached apart")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    if not a.report_only:
        results = run_campaign(seeds, a.smoke, a.jobs, tasks=campaign_tasks(seeds, a.smoke),
                               then=confirm_when_tuned(seeds, a.smoke))
        if any(r["status"] != "ok" for r in results):
            print("some runs failed: see their JSON's traceback", file=sys.stderr)
    if a.smoke:
        from .campaign_report import write_alone

        print(f"wrote {write_alone(SMOKE_TAG)}")
    else:
        from .report import write_report

        print(f"wrote {write_report(1.0)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
