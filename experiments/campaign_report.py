"""The campaign's tables and plot (issue 22), from the cached runs: a section of RESULTS.md."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from .campaign_env import SMOKE_TAG, STAGES, budget_for, same_budget, split_for, tasks_for
from .campaign_levers import chosen, confirm_lines, confirm_summary, tuning_lines
from .campaign_rule import WORST_DROP_GOAL, greedy, too_low, worst_early
from .common import COLORS, first_reaching, fmt_ci, mean_ci, read_json, results_root
from .metrics import rl_metrics

# the goals of issue 22 (the other, no worst point more than 10% below: campaign_rule.WORST_DROP_GOAL)
STEPS_RATIO_GOAL = 1 / 3       # surgery's steps to each threshold against scratch-after-each-change's


def load(tag: str) -> dict[tuple[int, str], dict[int, dict]]:
    """(stage, variant) -> seed -> run, the finished runs of the current budget only."""
    budget = budget_for(tag != "")
    root = results_root() / "runs" / f"campaign{tag}"
    out: dict[tuple[int, str], dict[int, dict]] = {}
    for p in sorted(root.glob("stage*/*/seed*.json")):
        try:
            r = read_json(p)
        except Exception:
            continue
        if r.get("status") == "ok" and same_budget(r, budget):
            out.setdefault((r["stage"], r["variant"]), {})[r["seed"]] = r
    return out


def reach(r: dict, threshold: float) -> float | None:
    """Steps from the run's start to its first greedy point at or above the threshold."""
    return rl_metrics(r, threshold)["steps_to_threshold"]


def scratch_run(runs, k: int, last: int, seed: int) -> dict | None:
    """Scratch after change k: its own run, or for the last stage (whose scratch was added late, for
    the machine time: the same run as the rerun's prefix) the rerun when that is missing."""
    own = runs.get((k, "scratch"), {}).get(seed)
    return own if own is not None or k != last else runs.get((k, "rerun"), {}).get(seed)


def _ci(vals, d: int = 1) -> str:
    m, h, _ = mean_ci(vals)
    return fmt_ci(m, h, d)


def _k(x: float) -> str:
    return f"{x / 1000:.0f}k"


def _steps(vals: list[float]) -> str:
    """Steps across seeds in thousands, mean ± 95% interval."""
    m, h, _ = mean_ci([v / 1000 for v in vals])
    return fmt_ci(m, h, 1) + "k"


def _updates(n: int) -> str:
    return f"{n} update" + ("" if n == 1 else "s")


def in_short(runs, budget: dict, seeds: list[int], split) -> list[str]:
    """The section's findings in a few generated lines (the tables below hold the numbers)."""
    last = len(STAGES) - 1
    exact = [STAGES[k].name for k in range(1, last + 1)
             if all(r["surgery"]["preserved"] for r in runs.get((k, "surgery"), {}).values())]
    window = budget["branch_updates"] + 1
    d_naive = []
    for k in range(1, last + 1):
        sr, nv = runs.get((k, "surgery"), {}), runs.get((k, "naive"), {})
        ks = [s for s in seeds if s in sr and s in nv]
        if ks:
            d_naive.append(float(np.mean([area(sr[s], window) - area(nv[s], window) for s in ks])))
    sr, rr = runs.get((last, "surgery"), {}), runs.get((last, "rerun"), {})
    ks = [s for s in seeds if s in sr and s in rr]
    out = ["In short:", ""]
    out.append(f"- the surgery kept the greedy return exactly at {len(exact)} of {last} changes "
               f"({', '.join(exact)}); where it did not, see below.")
    if d_naive:
        out.append(f"- against the naive load from the same agent, its greedy area over the branch was ahead by "
                   f"{min(d_naive):.0f} to {max(d_naive):.0f} (mean by stage)"
                   + (": the naive load lost the skill the surgery kept at every change." if min(d_naive) > 0 else "."))
    if ks:
        d = [greedy(sr[s])[-1] - greedy(rr[s])[-1] for s in ks]
        m, h, _ = mean_ci(d)
        verdict = ("ahead of" if m - h > 0 else "behind" if m + h < 0 else "level with")
        base = runs.get((0, "surgery"), {})
        n0 = budget["base_updates"]
        faster = [greedy(rr[s])[n0] - greedy(base[s])[-1] for s in ks if s in base]
        why = (f"; at the base's budget the rerun was ahead of the base by {fmt_ci(*mean_ci(faster)[:2])}: the final "
               "architecture learns faster from zero than the base did (the plot), so what the campaign saves is "
               "the retraining after each change, not steps against a rerun" if faster and mean_ci(faster)[0]
               - mean_ci(faster)[1] > 0 else "")
        out.append(f"- after the whole campaign the agent is {verdict} one rerun of the final architecture from zero "
                   f"with the same total steps ({fmt_ci(m, h)}, paired){why}.")
    name = chosen(runs, budget, split)
    out.append("- point 4 (a lever of `continue_from` for the first updates, tuned on stages 1-2 and seeds 0-1): "
               + (f"the rule chose {name}; " + (confirm_summary(runs, budget, split) or "its confirmation did not run.")
                  if name else "not every lever's tuning ran."))
    return out + [""]


def preserve_lines(runs, seeds: list[int]) -> list[str]:
    """Where the default surgery did not preserve the function exactly, and by how much."""
    out = []
    for k in range(1, len(STAGES)):
        rs = [r for s, r in runs.get((k, "surgery"), {}).items() if s in seeds]
        bad = [r["surgery"]["max_abs_diff"] for r in rs if not r["surgery"]["preserved"]]
        if bad:
            out.append(f"{STAGES[k].name}: not preserved on {len(bad)} of {len(rs)} seeds, the largest output "
                       f"difference on the verification inputs {max(bad):.3g}")
    if not out:
        return ["The surgery preserved the function on every stage and seed (onnxruntime verification).", ""]
    return ["Where the surgery did not preserve the function (onnxruntime verification): " + "; ".join(out)
            + ". An added layer after a Tanh cannot be an exact identity: the copy makes tanh(h) into "
            "tanh(tanh(h)).", ""]


def stage_rows(runs, budget: dict, seeds: list[int]) -> tuple[list[str], dict]:
    """The per-stage table (one row per surgery) and the numbers the goals are checked on."""
    T, last = budget["threshold"], len(STAGES) - 1
    cap = budget["scratch_cap_updates"] * budget["n_envs"] * budget["n_steps"]
    stage_steps = budget["stage_updates"] * budget["n_envs"] * budget["n_steps"]
    lines = ["| stage (change) | before the surgery | just after | worst, first 10% | surgery: steps to "
             "threshold | scratch: steps to threshold | surgery / scratch | cumulative steps saved | "
             "seeds below -10% | surgery - scratch, greedy area over the stage |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    saved = {s: 0.0 for s in seeds}
    goals: dict = {"ratio": [], "drops": []}
    for k in range(1, last + 1):
        sr = runs.get((k, "surgery"), {})
        sc_runs = {s: r for s in seeds if s in sr and (r := scratch_run(runs, k, last, s)) is not None}
        ks = list(sc_runs)
        if not ks:
            continue
        before = [float(np.mean(sr[s]["pre_eval"])) for s in ks]
        after = [float(greedy(sr[s])[0]) for s in ks]
        worst = [worst_early(sr[s], budget) for s in ks]
        # not reached: counted at the budget (surgery) or the cap (scratch), so the ratio is a bound
        su = [reach(sr[s], T) for s in ks]
        sc = [reach(sc_runs[s], T) for s in ks]
        rerun_steps = budget["base_updates"] * budget["n_envs"] * budget["n_steps"] + stage_steps * k
        limits = [cap if sc_runs[s]["variant"] == "scratch" else rerun_steps for s in ks]
        limit = max(limits)
        su_c = [stage_steps if x is None else x for x in su]
        sc_c = [lim if x is None else x for x, lim in zip(sc, limits)]
        for s, a, b in zip(ks, su_c, sc_c):
            saved[s] += b - a
        drops = [s for s, w, b in zip(ks, worst, before) if too_low(w, b)]
        ratio = sum(su_c) / sum(sc_c) if sum(sc_c) else float("nan")
        goals["ratio"].append((STAGES[k].name, ratio, sum(x is None for x in su), sum(x is None for x in sc)))
        # where each drop happened: the surgery's own change (just after), or the first update(s)
        at_surgery = [s for s, a, b in zip(ks, after, before) if s in drops and too_low(a, b)]
        goals["drops"].append((STAGES[k].name, drops, [w - b for w, b in zip(worst, before)], at_surgery))
        goals["steps"] = [x + y for x, y in zip(goals.get("steps", (0.0, 0.0)), (sum(su_c), sum(sc_c)))]
        miss_su = sum(x is None for x in su)
        miss_sc = sum(x is None for x in sc)
        n = budget["stage_updates"] + 1
        d_area = [area(sr[s], n) - area(sc_runs[s], n) for s in ks]
        lines.append(
            f"| {k} {STAGES[k].name} ({STAGES[k].change}) | {_ci(before)} | {_ci(after)} | {_ci(worst)} | "
            f"{_steps(su_c)}{f' ({miss_su} not reached: {_k(stage_steps)})' if miss_su else ''} | "
            f"{_steps(sc_c)}{f' ({miss_sc} not reached: {_k(limit)})' if miss_sc else ''} | "
            f"{fmt_ci(ratio, float('nan'), 2)} | {_steps([saved[s] for s in ks])} | {len(drops)} of {len(ks)} | {_ci(d_area)} |")
    return lines, goals


def area(r: dict, n: int) -> float:
    """The mean of a run's first ``n`` greedy points; a run that stopped early (scratch at the
    threshold) holds its last value."""
    g = greedy(r)[:n]
    return float(np.concatenate([g, np.full(n - len(g), g[-1])]).mean())


def from_zero_lines(runs, budget: dict, seeds: list[int]) -> list[str]:
    """Scratch's steps to the threshold where it ran long enough to reach it: the base (stage 0's
    architecture from zero) and the rerun (the last stage's)."""
    T, last, u = budget["threshold"], len(STAGES) - 1, budget["n_envs"] * budget["n_steps"]
    out = []
    for key, what, steps in (((0, "surgery"), "the base (stage 0 from zero)", budget["base_updates"] * u),
                             ((last, "rerun"), "the rerun (the final architecture from zero)",
                              (budget["base_updates"] + budget["stage_updates"] * last) * u)):
        rs = [runs.get(key, {}).get(s) for s in seeds]
        got = [reach(r, T) for r in rs if r is not None]
        hit = [x for x in got if x is not None]
        if got:
            out.append(f"{what}: {len(hit)} of {len(got)} seeds reached greedy {T:g}"
                       + (f", after {_ci(hit, 0)} steps" if hit else "")
                       + f" (of {steps:,})")
    if not out:
        return []
    return ["Scratch from zero where it ran long enough to reach the threshold: " + "; ".join(out)
            + ". Scratch after changes 1-4 is capped well below that (the budget), so its steps above are "
            "lower bounds.", ""]


# A second level, a skill the base never had (chosen by the first campaign, after its -200 proved too
# weak): how many total steps the chain and the rerun need to reach it.
SKILL = 100.0


def chain_curve(runs, budget: dict, seed: int) -> tuple[list[float], list[float]] | None:
    """The chain's greedy return against the campaign's total steps (None unless every stage ran)."""
    off = offsets(budget)
    xs: list[float] = []
    ys: list[float] = []
    for k in range(len(STAGES)):
        r = runs.get((k, "surgery"), {}).get(seed)
        if r is None:
            return None
        xs += [off[k] + s for s in r["eval_steps"]]
        ys += list(greedy(r))
    return xs, ys


def skill_lines(runs, budget: dict, seeds: list[int]) -> list[str]:
    last = len(STAGES) - 1
    rows = []
    for s in seeds:
        c, rr = chain_curve(runs, budget, s), runs.get((last, "rerun"), {}).get(s)
        if c is None or rr is None:
            continue
        rows.append((s, first_reaching(*c, SKILL), reach(rr, SKILL)))
    if not rows:
        return []
    total = (budget["base_updates"] + budget["stage_updates"] * last) * budget["n_envs"] * budget["n_steps"]

    def txt(x):
        return "not reached" if x is None else f"{x:,.0f}"
    return [f"Steps to greedy {SKILL:g} (a skill the base never had), campaign total steps of "
            f"{total:,}: " + "; ".join(f"seed {s}: the campaign {txt(a)}, the rerun {txt(b)}" for s, a, b in rows)
            + ".", ""]


def weak_threshold_line(runs, budget: dict, seeds: list[int]) -> list[str]:
    """How often a fresh agent passed the threshold at once: the greedy return of 10 episodes is noisy."""
    fresh = [r for (k, v), by in runs.items() if v in ("scratch", "rerun") or (k == 0 and v == "surgery")
             for s, r in by.items() if s in seeds]
    early = [r for r in fresh if (x := reach(r, budget["threshold"])) is not None
             and x <= budget["n_envs"] * budget["n_steps"]]
    if not fresh:
        return []
    return [f"Runs from zero that passed the threshold by their first update: {len(early)} of {len(fresh)} "
            "(a fresh agent's greedy return on 10 episodes is noisy: it can pass by chance, so steps to this "
            "threshold say little; the greedy areas and the rerun comparison below say more).", ""]


def coverage_lines(runs, seeds: list[int]) -> list[str]:
    """Which planned runs are missing from the tables (a run that did not finish in the session)."""
    missing = [t for t in tasks_for(seeds) if t.seed not in runs.get((t.stage, t.variant), {})]
    cpu = sum(r.get("cpu_seconds", 0.0) for by in runs.values() for r in by.values())
    out = [f"CPU time of the runs reported: {cpu / 60:.0f} minutes (one thread each)."]
    if missing:
        by: dict[str, list[str]] = {}
        for t in missing:
            by.setdefault(t.variant, []).append(f"{STAGES[t.stage].name}/seed{t.seed}")
        out.append("Not run (the session's machine time ran out; `python -m experiments.campaign` resumes "
                   "them): " + "; ".join(f"{v}: {', '.join(x)}" for v, x in by.items()) + ".")
    return [" ".join(out), ""]


def branch_rows(runs, budget: dict, seeds: list[int]) -> list[str]:
    """surgery against naive and keep over the branches' window, paired by seed."""
    window = budget["branch_updates"] * budget["n_envs"] * budget["n_steps"]
    lines = [f"| stage | just after: surgery / naive / keep | worst in the first {_k(window)}: surgery / naive / "
             f"keep | surgery - naive, greedy area | surgery - keep, greedy area |", "|---|---|---|---|---|"]
    for k in range(1, len(STAGES)):
        got = {v: runs.get((k, v), {}) for v in ("surgery", "naive", "keep")}
        ks = [s for s in seeds if all(s in g for g in got.values())]
        if not ks:
            continue
        cut = {v: [_upto(got[v][s], window) for s in ks] for v in got}
        just = " / ".join(_ci([greedy(r)[0] for r in cut[v]]) for v in cut)
        worst = " / ".join(_ci([greedy(r).min() for r in cut[v]]) for v in cut)
        ar = {v: [greedy(r).mean() for r in cut[v]] for v in cut}
        d_n = _ci([a - b for a, b in zip(ar["surgery"], ar["naive"])])
        d_k = _ci([a - b for a, b in zip(ar["surgery"], ar["keep"])])
        same = all(r["eval_returns"] == q["eval_returns"] for r, q in zip(cut["surgery"], cut["keep"]))
        lines.append(f"| {k} {STAGES[k].name} | {just} | {worst} | {d_n} | {d_k}"
                     f"{' (keep ran identically: the same surgery result)' if same else ''} |")
    return lines


def _upto(r: dict, steps: float) -> dict:
    keep = [i for i, s in enumerate(r["eval_steps"]) if s <= steps]
    return dict(r, eval_steps=[r["eval_steps"][i] for i in keep], eval_returns=[r["eval_returns"][i] for i in keep])


def rerun_rows(runs, seeds: list[int]) -> list[str]:
    """The campaign's final agent against one from-scratch run of its architecture, same steps."""
    last = len(STAGES) - 1
    sr, rr = runs.get((last, "surgery"), {}), runs.get((last, "rerun"), {})
    ks = [s for s in seeds if s in sr and s in rr]
    if not ks:
        return []
    camp = [greedy(sr[s])[-1] for s in ks]
    re = [greedy(rr[s])[-1] for s in ks]
    return ["| | final greedy return |", "|---|---|", f"| campaign (surgery chain) | {_ci(camp)} |",
            f"| rerun (final architecture from zero, the same total steps) | {_ci(re)} |",
            f"| campaign - rerun (paired) | {_ci([a - b for a, b in zip(camp, re)])} |"]


def offsets(budget: dict) -> list[int]:
    """Total environment steps of the campaign at the start of each stage."""
    u = budget["n_envs"] * budget["n_steps"]
    return [0] + [(budget["base_updates"] + budget["stage_updates"] * (k - 1)) * u for k in range(1, len(STAGES))]


def _mean_curve(rs: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Mean greedy curve over runs on the longest run's steps; a run that stopped early (scratch at
    the threshold) holds its last value."""
    longest = max(rs, key=lambda r: len(r["eval_steps"]))
    n = len(longest["eval_steps"])
    ys = [np.concatenate([greedy(r), np.full(n - len(r["eval_steps"]), greedy(r)[-1])]) for r in rs]
    return np.asarray(longest["eval_steps"], dtype=float), np.mean(ys, axis=0)


LABELS = {"surgery": "surgery (the campaign)", "naive": "naive load (a branch)", "keep": "keep (a branch)",
          "scratch": "scratch after each change (drawn from the change)"}


def plot(runs, budget: dict, seeds: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    off, last = offsets(budget), len(STAGES) - 1
    fig, ax = plt.subplots(figsize=(12, 5))
    for k in range(len(STAGES)):
        styles: tuple[tuple[str, dict[str, Any]], ...] = (("surgery", dict(color=COLORS["transfer"], lw=2.4)),
                         ("naive", dict(color=COLORS["naive"], lw=1.2)), ("keep", dict(color=COLORS["keep"], lw=1.2)),
                         ("scratch", dict(color=COLORS["scratch"], lw=1.2, ls="--")))
        for v, style in styles:
            rs = [runs[(k, v)][s] for s in seeds if s in runs.get((k, v), {})]
            if not rs:
                continue
            x, y = _mean_curve(rs)
            # the chain's stage k starts where its stage k-1 ended; scratch after change k too
            first = k == (0 if v == "surgery" else 1)
            ax.plot(x + off[k], y, label=LABELS[v] if first else None, **style)
        if k:
            ax.axvline(off[k], color="grey", lw=0.8, ls=":")
            ax.text(off[k], 1.0, f" {STAGES[k].name}", transform=ax.get_xaxis_transform(), va="top", fontsize=8)
    rr = [runs[(last, "rerun")][s] for s in seeds if s in runs.get((last, "rerun"), {})]
    if rr:
        x, y = _mean_curve(rr)
        ax.plot(x, y, color="black", lw=1.4, label="rerun (final architecture from zero)")
    ax.axhline(budget["threshold"], color="grey", lw=1, ls="--")
    ax.set_xlabel("total environment steps of the campaign (scratch after change k drawn from the change)")
    ax.set_ylabel(f"greedy return, {budget['n_eval']} fixed episodes")
    ax.set_title(f"LunarLander: one PPO agent through {last} surgeries (mean of {len(seeds)} seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def goal_lines(goals: dict) -> list[str]:
    if not goals["ratio"]:
        return []
    worst_ratio = max(r for _, r, _, _ in goals["ratio"])
    out = ["Against the goals (fixed before the run):", "",
           f"- steps to each threshold, surgery / scratch at most {STEPS_RATIO_GOAL:.2f}: "
           + ("met on every stage" if worst_ratio <= STEPS_RATIO_GOAL else "missed on "
              + ", ".join(f"{n} ({r:.2f})" for n, r, _, _ in goals["ratio"] if r > STEPS_RATIO_GOAL))
           + "; " + ", ".join(f"{n} {r:.2f}" + (f" ({a} surgery, {b} scratch seeds not reached: counted at "
                                                "the budget, so a bound)" if a or b else "")
                              for n, r, a, b in goals["ratio"]) + ".",
           f"- no stage's worst point more than {WORST_DROP_GOAL:.0%} below its pre-surgery return: "
           + ("met on every stage and seed" if not any(d for _, d, _, _ in goals["drops"]) else "missed: "
              + "; ".join(f"{n}, seeds {', '.join(map(str, d))} (worst - before: {min(x for x in diff):.1f}; "
                          + (f"already just after the surgery: seeds {', '.join(map(str, at))}" if at
                             else "at the first update, not the surgery")
                          + ")" for n, d, diff, at in goals["drops"] if d)) + ".", ""]
    su, sc = goals["steps"]
    out.insert(3, f"- across the whole campaign (every stage's steps summed, seeds paired): surgery / scratch = "
               f"{su / sc:.2f} ({su:,.0f} against {sc:,.0f} steps; the goal at most {STEPS_RATIO_GOAL:.2f}, OpenAI's "
               "saving was about 4x)." if sc else "")
    return out


def noise_lines(runs, seeds: list[int]) -> list[str]:
    """What one PPO update does to the greedy return with no surgery before it: the chain's updates
    after the first of each stage, against the same 10% rule. The worst point above includes the
    stage's first update, so this is the rate to hold it against."""
    pairs = [(g[i], g[i + 1]) for k in range(1, len(STAGES)) for s in seeds
             if (r := runs.get((k, "surgery"), {}).get(s)) is not None
             for g in [greedy(r)] for i in range(1, len(g) - 1)]
    after = [(g[0], g[1]) for k in range(1, len(STAGES)) for s in seeds
             if (r := runs.get((k, "surgery"), {}).get(s)) is not None for g in [greedy(r)] if len(g) > 1]
    if not pairs or not after:
        return []
    n_drop = sum(too_low(b, a) for a, b in pairs)
    n_after = sum(too_low(b, a) for a, b in after)
    return [f"One PPO update, no surgery before it (the chain's second update of each stage): the greedy return "
            f"fell more than {WORST_DROP_GOAL:.0%} in {n_drop} of {len(pairs)} cases; the first update after a "
            f"surgery: {n_after} of {len(after)}. The surgery's own change is the just-after column.", ""]


def section(tag: str = "") -> list[str]:
    """RESULTS.md's campaign section (and its plot, saved beside the other plots)."""
    runs = load(tag)
    if not runs:
        return []
    budget = dataclasses.asdict(budget_for(tag == SMOKE_TAG))
    base = runs.get((0, "surgery"), {})
    seeds = sorted(base)   # every seed whose base ran; a table row uses the seeds that have its runs
    u = budget["n_envs"] * budget["n_steps"]
    md = ["## The surgery campaign (issue 22)", "",
          "One PPO agent on LunarLander-v3 carried through five changes by onnx-surgery's public API "
          "(`converters.sb3.export`, `onnx_surgery.surgery` with its default preserving init, "
          "`converters.sb3.load_weights`), against the same change done other ways. Generated by "
          "`python -m experiments.campaign` (`--report-only` regenerates this from the cached runs under "
          f"`experiments/results/runs/campaign{tag}/`).", "",
          "The first campaign (2 updates a stage, threshold -200, no levers) is archived apart, under "
          "`experiments/results/runs/campaign@2u/` (its plot `results/campaign@2u.png`); none of its runs is "
          "in these tables.", "",
          "| stage | the change | observations | actions | pi and vf networks |", "|---|---|---|---|---|"]
    md += [f"| {k} {s.name} | {s.change} | {len(s.obs_units())} | {len(s.actions)} | {list(s.net_arch)} |"
           for k, s in enumerate(STAGES)]
    md += ["", f"PPO (SB3 `MlpPolicy`, separate pi/vf networks, Tanh) with the RL Zoo's LunarLander settings "
               f"(n_envs {budget['n_envs']}, n_steps {budget['n_steps']}, n_epochs 4, gae_lambda 0.98, "
               f"gamma 0.999, ent_coef 0.01) but batch_size {budget['batch_size']} (the Zoo's is 64): on this "
               "2-core machine that is 3,000 environment steps/s against 1,400, the one change made for the "
               f"budget. One update = {u:,} steps. The base trains {budget['base_updates']} updates "
               f"({budget['base_updates'] * u:,} steps) from zero; every stage after it trains "
               f"{budget['stage_updates']} updates ({budget['stage_updates'] * u:,} steps) after its surgery. "
               f"Greedy return: the deterministic policy on {budget['n_eval']} fixed episodes (env seeds "
               "10000+i), before the first update and after every update (the policy only moves at an "
               f"update). Threshold, fixed before the run: greedy {budget['threshold']:g} at every stage.", "",
           "Variants, paired by seed (at stage k every variant's new agent has the same init and env seeds):", "",
           "- **surgery**: the chain; the stage k-1 agent through the default surgery into stage k's agent.",
           "- **naive**: from the same stage k-1 agent, every state_dict entry whose name and shape are "
           "unchanged copied (what `strict=False` users do); the rest fresh. "
           f"{_updates(budget['branch_updates'])}, then the branch ends.",
           "- **keep**: the same with `surgery(init=\"keep\")` (Canal and Taschin 2020); "
           f"{_updates(budget['branch_updates'])}.",
           f"- **scratch**: stage k's agent from zero, until its greedy return reaches the threshold or "
           f"{budget['scratch_cap_updates']} updates ({budget['scratch_cap_updates'] * u:,} steps; 3x the stage's "
           "budget was planned, cut to 2x when the machine gave the campaign under half a core). The last "
           "stage's scratch is the rerun's prefix (the same run).",
           f"- **rerun**: the final architecture from zero for the campaign's whole budget "
           f"({budget['base_updates'] + budget['stage_updates'] * (len(STAGES) - 1)} updates), OpenAI's rerun.",
           "", f"Seeds: {', '.join(map(str, seeds)) or 'none finished'}. ± is the 95% t interval across seeds; "
           "differences are paired by seed. A run that did not reach the threshold is counted at its "
           "budget (the chain's stage) or cap (scratch), so its steps and the savings are bounds.", ""]
    table, goals = stage_rows(runs, budget, seeds)
    md += in_short(runs, budget, seeds, split_for(tag == SMOKE_TAG))
    md += ["### Each surgery", "", *table, "",
           "Worst, first 10%: the lowest greedy point in the first 10% of the stage's budget, and at least "
           "through its first update. Seeds below -10%: how many seeds' worst point fell more than 10% "
           "(of |before|) below the return before the surgery.", ""]
    md += from_zero_lines(runs, budget, seeds) + weak_threshold_line(runs, budget, seeds)
    md += goal_lines(goals) + noise_lines(runs, seeds) + preserve_lines(runs, seeds)
    md += ["### Surgery against the naive load and keep (each branch from the same agent)", "",
           *branch_rows(runs, budget, seeds), "",
           "Greedy area: the mean greedy return over the branch's evaluation points.", ""]
    md += lever_section(runs, budget, tag)
    rr = rerun_rows(runs, seeds)
    if rr:
        md += ["### The campaign against one rerun", "", *rr, "", *skill_lines(runs, budget, seeds)]
    png = results_root() / f"campaign{tag}.png"
    try:
        plot(runs, budget, seeds, png)
        md += [f"![campaign](results/{png.name})", ""]
    except Exception as e:  # a plot must not stop the report
        md += [f"(plot failed: {e!r})", ""]
    md += coverage_lines(runs, seeds)
    md += ["Commands: `python -m experiments.campaign` (5 seeds, `--jobs 2`), "
           "`python -m experiments.campaign --report-only`, `python -m experiments.campaign --smoke`.", ""]
    return md


def lever_section(runs, budget: dict, tag: str) -> list[str]:
    from . import campaign_rule

    split = split_for(tag == SMOKE_TAG)
    lines = tuning_lines(runs, budget, split)
    if not lines:
        return []
    rule = campaign_rule.__doc__.split("\n\n", 1)[1].strip()
    return (["### Point 4: a lever of `continue_from` for the first updates after a surgery", "",
             "The rule, fixed before any lever ran (experiments/campaign_rule.py):", "", rule, ""]
            + lines + confirm_lines(runs, budget, split))


def write_alone(tag: str) -> Path:
    """The section alone, as ``campaign<tag>.md`` in the results tree (the smoke budget's report; the
    full budget's section is in RESULTS.md, through experiments/report.py)."""
    out = results_root() / f"campaign{tag}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(section(tag)))
    return out
