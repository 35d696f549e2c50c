"""``python -m experiments``: run (or resume) the experiments, then write the
plots and RESULTS.md."""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import sys
import time

from .common import DEFAULT_SEEDS, read_json, run_path, scale_tag, write_json

SMOKE_SCALE = 0.05


def cached(name: str, variant: str, seed: int, tag: str) -> dict | None:
    from .definitions import same_settings

    p = run_path(name, variant, seed, tag)
    if p.exists():
        try:
            r = read_json(p)
        except Exception:
            return None
        if r.get("status") == "ok" and same_settings(name, r):
            return r
    return None


def _worker(name: str, variant: str, seed: int, scale: float, tag: str, force: bool = False) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import logging
    import warnings

    warnings.filterwarnings("ignore")
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    from .definitions import run_one

    hit = None if force else cached(name, variant, seed, tag)  # another runner may have done it
    if hit is not None:
        return hit
    res = run_one(name, variant, seed, scale, tag)
    write_json(run_path(name, variant, seed, tag), res)
    return res


def run_all(names: list[str], seeds: list[int] | None, scale: float, jobs: int, force: bool = False,
            variants: list[str] | None = None, log=print) -> list[dict]:
    """Run every missing (experiment, variant, seed); a variant that starts
    from the old model waits for that seed's old run.  ``seeds`` None: each
    experiment's default.  Returns all results."""
    from .definitions import EXPERIMENTS, continue_config, needs_old

    tag = scale_tag(scale)
    todo, done = [], []
    for name in names:
        exp = EXPERIMENTS[name]
        extra = [v for v in (variants or []) if v not in exp.variants]
        for seed in (seeds if seeds is not None else range(exp.default_seeds)):
            for v in list(exp.variants) + extra:
                if variants and v not in variants and not (v == "old"):
                    continue
                r = None if force else cached(name, v, seed, tag)
                if r is not None:
                    done.append(r)
                else:
                    todo.append((name, v, seed))
    # A cached old run whose model files are gone (a fresh clone keeps the
    # JSON, not the models) is run again when a variant still needs it.
    from .common import model_dir

    retrain: set = set()
    for name, v, seed in list(todo):
        if needs_old(v) and (name, "old", seed) not in todo:
            d = model_dir(name, seed, tag)
            # the continue variants need the old agent's replay buffer too
            buffer_missing = continue_config(v) is not None and not (d / "old_buffer.pkl").exists()
            if buffer_missing or not ((d / "old.pt").exists() or (d / "old_policy.pt").exists()):
                done = [r for r in done if not (r["experiment"] == name and r["variant"] == "old"
                                                and r["seed"] == seed)]
                todo.append((name, "old", seed))
                retrain.add((name, "old", seed))   # its JSON is cached: the worker must not skip it
    n_total = len(todo)
    if n_total == 0:
        log(f"all {len(done)} runs cached")
        return done
    old_ok = {(r["experiment"], r["seed"]) for r in done if r["variant"] == "old"}
    old_failed: set = set()
    waiting = [t for t in todo if needs_old(t[1]) and (t[0], t[2]) not in old_ok]
    ready = [t for t in todo if t not in waiting]
    # Experiment by experiment and seed by seed, so that wherever a long run
    # is stopped, the finished experiments and seeds are complete.
    order = {n: i for i, n in enumerate(EXPERIMENTS)}
    vorder = {v: i for i, v in enumerate(["old", "scratch", "transfer", "keep", "naive"])}

    def prio(t):
        return (order[t[0]], t[2], vorder.get(t[1], 9))
    t0 = time.time()
    finished = 0
    log(f"{n_total} runs to do ({len(done)} cached), {jobs} job(s)")

    def report(res: dict) -> None:
        nonlocal finished
        finished += 1
        msg = _summary(res)
        log(f"[{finished}/{n_total} {time.time() - t0:6.0f}s] {res['experiment']}/{res['variant']}"
            f"/seed{res['seed']} {res['status']} in {res['seconds']:.0f}s {msg}")
        done.append(res)
        if res["variant"] == "old":
            key = (res["experiment"], res["seed"])
            (old_ok if res["status"] == "ok" else old_failed).add(key)

    def release() -> list:
        out = []
        for t in list(waiting):
            key = (t[0], t[2])
            if key in old_ok:
                waiting.remove(t)
                out.append(t)
            elif key in old_failed:
                waiting.remove(t)
                report(dict(experiment=t[0], variant=t[1], seed=t[2], status="error",
                            seconds=0.0, error="old run failed"))
        return out

    if jobs <= 1:
        while ready or waiting:
            if not ready:
                ready += release()
                if not ready:
                    break
                continue
            ready.sort(key=prio)
            t = ready.pop(0)
            report(_worker(*t, scale, tag, force or t in retrain))
            ready += release()
        return done

    with cf.ProcessPoolExecutor(max_workers=jobs) as ex:
        pending: dict = {}
        while ready or pending:
            ready.sort(key=prio)
            while ready and len(pending) < jobs:
                t = ready.pop(0)
                pending[ex.submit(_worker, *t, scale, tag, force or t in retrain)] = t
            if not pending:
                break
            fin, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for f in fin:
                t = pending.pop(f)
                try:
                    res = f.result()
                except Exception as e:  # a crashed worker
                    res = dict(experiment=t[0], variant=t[1], seed=t[2], status="error",
                               seconds=0.0, error=repr(e))
                report(res)
            ready += release()
        release()
    return done


def _summary(res: dict) -> str:
    import numpy as np

    if res.get("status") != "ok":
        return res.get("error", "")[:200]
    if "curve" in res:
        c0, c1 = res["curve"][0], res["curve"][-1]
        acc = f" acc {c0.get('accuracy', float('nan')):.3f}->{c1.get('accuracy', float('nan')):.3f}" \
            if "accuracy" in c1 else ""
        return f"test loss {c0['loss']:.3f}->{c1['loss']:.3f}{acc}"
    ev = [float(np.mean(r)) for r in res["eval_returns"]]
    return f"greedy return {ev[0]:.1f}->{ev[-1]:.1f} (mean {np.mean(ev):.1f})"


def main(argv=None) -> int:
    from .definitions import EXPERIMENTS

    ap = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    ap.add_argument("--only", action="append", metavar="NAME",
                    help=f"run only these experiments (repeatable, or comma-separated): "
                         f"{', '.join(EXPERIMENTS)}")
    ap.add_argument("--seeds", type=int, default=None,
                    help=f"number of seeds, 0..N-1 (default {DEFAULT_SEEDS}; 2 for the two "
                         f"experiments beyond the paper's, lunar_actions and cartpole_lstm)")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="seeds FIRST..FIRST+N-1 (the confirmation seeds: --first-seed 10 --seeds 20)")
    ap.add_argument("--variant", action="append", metavar="NAME",
                    help="run only these variants (and the old runs they need); repeatable or "
                         "comma-separated; also the continue variants recipe, cand_*")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                    help="parallel worker processes (default: min(2, cores))")
    ap.add_argument("--budget-scale", type=float, default=1.0,
                    help="multiply every step/epoch budget (results cached apart)")
    ap.add_argument("--smoke", action="store_true",
                    help=f"tiny budgets: --budget-scale {SMOKE_SCALE}, one seed unless --seeds")
    ap.add_argument("--force", action="store_true", help="re-run even cached runs")
    ap.add_argument("--report-only", action="store_true", help="only rewrite plots and RESULTS.md")
    ap.add_argument("--no-report", action="store_true", help="do not rewrite plots and RESULTS.md")
    ap.add_argument("--list", action="store_true", help="list the experiments and exit")
    a = ap.parse_args(argv)
    if a.list:
        for n, e in EXPERIMENTS.items():
            print(f"{n:16s} {e.title}")
        return 0
    names = []
    for item in a.only or []:
        names += [x.strip() for x in item.split(",") if x.strip()]
    names = names or list(EXPERIMENTS)
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        ap.error(f"unknown experiment(s) {unknown}; choose from {list(EXPERIMENTS)}")
    scale = SMOKE_SCALE if a.smoke else a.budget_scale
    seeds = list(range(a.first_seed, a.first_seed + a.seeds)) if a.seeds is not None else \
        ([a.first_seed] if a.smoke else None)
    variants = [x.strip() for item in a.variant or [] for x in item.split(",") if x.strip()] or None
    if not a.report_only:
        from .surgery_step import available

        ok, why = available()
        if not ok:
            print(f"warning: surgery API not available ({why}); transfer/keep runs will fail "
                  f"and be retried on the next invocation", file=sys.stderr)
        t0 = time.time()
        results = run_all(names, seeds, scale, a.jobs, force=a.force, variants=variants)
        print(f"done in {time.time() - t0:.0f}s")
        errors = [r for r in results if r.get("status") != "ok"]
        if errors:
            print(f"{len(errors)} run(s) failed; see their JSON under experiments/results/runs/")
    if not a.no_report:
        from .report import write_report

        path = write_report(scale, argv_for_report=sys.argv[1:] if argv is None else list(argv))
        print(f"wrote {path}")
    return 0
