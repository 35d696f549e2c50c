"""The continue-to-train study (issue 14): candidates on the tuning seeds, the chosen recipe against
scratch and the paper's keep on confirmation seeds the choice never saw; tables and plots."""
from __future__ import annotations

import math

import numpy as np

from .common import COLORS, fmt_ci, mean_ci
from .metrics import rl_metrics

TUNING_SEEDS = list(range(10))
CONFIRM_SEEDS = list(range(10, 30))
METRICS = [("mean_all", "greedy, area under the curve"), ("mean_last20", "greedy, last 20%"),
           ("train_mean_all", "training episodes, area"), ("train_mean_last20", "training episodes, last 20%"),
           ("train_step_weighted", "training episodes, area weighted by length")]
COMPARED = ("recipe", "scratch", "keep")
# How the recipe is chosen on the tuning seeds: the candidate with the largest mean, over the tuning
# experiments that ran, of its difference to scratch in greedy area plus training-episode area.
RULE = ("the candidate (the cand_* and the plain transfer and keep, which carry nothing) with the "
        "largest mean, over the tuning experiments, of its mean over that experiment's tuning seeds of "
        "(greedy area - scratch's) + (training-episode area - scratch's)")


def study_intro() -> list[str]:
    from onnx_surgery.converters.sb3_continue import RECIPE, RECIPE_SURGERY

    carried = ", ".join(k for k, v in RECIPE.items() if v) or "nothing"
    not_carried = ", ".join(k for k, v in RECIPE.items() if not v) or "nothing"
    return [
        "## Continuing to train: the recipe (issue 14)", "",
        "Candidates for how to continue after the surgery (`cand_*`, all DQN, through "
        "`converters.sb3.load_weights(new, result, continue_from=old, ...)`) are run on tuning seeds "
        f"(planned {TUNING_SEEDS[0]}-{TUNING_SEEDS[-1]}; the tables say which ran); the recipe is chosen by "
        f"one rule: {RULE}. The recipe then runs, with scratch and the paper's keep, on confirmation seeds "
        f"(planned {CONFIRM_SEEDS[0]}-{CONFIRM_SEEDS[-1]}), which the choice never saw.", "",
        f"The recipe (the continue path's default, `converters/sb3_continue.py`): surgery "
        f"`{RECIPE_SURGERY}`; carried from the old agent: {carried}; not carried: {not_carried}.", "",
        "Area under the curve = the mean return over all evaluation points (greedy) or all training "
        "episodes; last 20% = the same over the last 20% of steps. Differences are paired by seed "
        "(same new-model initialisation), mean ± 95% t interval. Only seeds where every compared "
        "variant finished are used; the seed lists say which.", "",
        "| experiment | tuning seeds run | confirmation seeds run | recipe - scratch, greedy area | "
        "recipe - scratch, training area |", "|---|---|---|---|---|",
    ]


def _ok(rs):
    return [r for r in rs if r.get("status") == "ok"]


def _by_seed(runs, v, seeds, threshold):
    return {r["seed"]: rl_metrics(r, threshold) for r in _ok(runs.get(v, [])) if r["seed"] in seeds}


def _seeds_txt(seeds) -> str:
    if not seeds:
        return "none"
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in _ranges(seeds)) + f" ({len(seeds)})"


def _ranges(seeds) -> list[tuple[int, int]]:
    out: list[list[int]] = []
    for s in sorted(seeds):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return [(a, b) for a, b in out]


def _seed_args(a: int, b: int) -> str:
    return (f" --first-seed {a}" if a else "") + f" --seeds {b - a + 1}"


def _ci(vals, d=1):
    m, h, _ = mean_ci(vals)
    return fmt_ci(m, h, d)


# transfer and keep are candidates too: the continue path carrying nothing (exploration restarts at
# 1.0 on an empty buffer), with init preserve and keep
PLAIN = ("transfer", "keep")


def candidates(runs) -> list[str]:
    return sorted(v for v in runs if v.startswith("cand_"))


def tuning_scores(exp, runs) -> dict[str, tuple[float, int]]:
    """Candidate -> (score of the rule on this experiment, seeds)."""
    sc = _by_seed(runs, "scratch", TUNING_SEEDS, exp.threshold)
    out = {}
    for v in candidates(runs) + [p for p in PLAIN if p in runs]:
        m = _by_seed(runs, v, TUNING_SEEDS, exp.threshold)
        seeds = sorted(set(m) & set(sc))
        if seeds:
            out[v] = (float(np.mean([m[s]["mean_all"] - sc[s]["mean_all"] + m[s]["train_mean_all"]
                                     - sc[s]["train_mean_all"] for s in seeds])), len(seeds))
    return out


def choose(all_runs: dict) -> tuple[str | None, list[str]]:
    """The rule applied across the tuning experiments: (the winning variant, table lines).
    ``all_runs``: experiment -> its runs (load_runs(..., "all")).  Each experiment's score is the mean
    over its tuning seeds; the overall score is the mean over the experiments that tuned."""
    from .definitions import EXPERIMENTS, VARIANT_LABEL

    per_exp, notes = {}, []
    for name, runs in all_runs.items():
        if candidates(runs):
            tvars, missing = _tuning_variants(runs)
            if missing:
                notes.append(f"{name}: {', '.join(f'`{v}`' for v in missing)} had no finished tuning seed")
            seeds = set(TUNING_SEEDS)
            for v in tvars:
                seeds &= {r["seed"] for r in _ok(runs[v])}
            sc = tuning_scores(EXPERIMENTS[name], {v: [r for r in runs[v] if r["seed"] in seeds] for v in tvars})
            if sc:   # candidates that ran on confirmation seeds only do not tune
                per_exp[name] = sc
    everywhere = set.intersection(*[set(sc) for sc in per_exp.values()]) if per_exp else set()
    variants = sorted(everywhere)
    partial = sorted(set().union(*[set(sc) for sc in per_exp.values()]) - everywhere) if per_exp else []
    if partial:
        notes.append(f"not scored (missing on some experiment): {', '.join(f'`{v}`' for v in partial)}")
    if not variants:
        return None, []
    names = list(per_exp)
    overall = {v: float(np.mean([per_exp[n][v][0] for n in names])) for v in variants}
    winner = max(overall, key=overall.get)
    lines = ["Rule scores on the tuning seeds, by experiment (seeds in brackets), and their mean:", "",
             "| variant | " + " | ".join(names) + " | mean |", "|---|" + "---|" * (len(names) + 1)]
    for v in sorted(variants, key=lambda v: -overall[v]):
        cells = [f"{per_exp[n][v][0]:+.1f} ({per_exp[n][v][1]})" for n in names]
        mark = "**" if v == winner else ""
        lines.append(f"| {mark}{VARIANT_LABEL.get(v, v)} (`{v}`){mark} | " + " | ".join(cells)
                     + f" | {mark}{overall[v]:+.1f}{mark} |")
    lines += [""] + ([f"Left out of the rule: {'; '.join(notes)}.", ""] if notes else [])
    return winner, lines


def _tuning_variants(runs) -> tuple[list[str], list[str]]:
    """(the variants a tuning table compares, those of them with no finished tuning seed)."""
    tvars = candidates(runs) + [v for v in PLAIN + ("scratch",) if v in runs]
    has = {v: any(r["seed"] in TUNING_SEEDS for r in _ok(runs[v])) for v in tvars}
    return [v for v in tvars if has[v]], [v for v in tvars if not has[v]]


def _identical(runs, variants, seeds) -> list[list[str]]:
    """Groups of variants whose curves are equal on every one of ``seeds``."""
    def key(v):
        by = {r["seed"]: r for r in _ok(runs[v])}
        return tuple((repr(by[s]["eval_returns"]), repr(by[s]["train_returns"])) for s in seeds)
    groups: dict = {}
    for v in variants:
        groups.setdefault(key(v), []).append(v)
    return [g for g in groups.values() if len(g) > 1]


def config_of(variant: str) -> dict | None:
    """The continue configuration a study variant stands for (the plain ones carry nothing)."""
    from .definitions import continue_config

    nothing = {k: False for k in ("optimizer", "exploration", "counters", "replay_buffer")}
    if variant in PLAIN:
        return dict(init={"transfer": "preserve", "keep": "keep"}[variant], perturb=None, carry=nothing)
    cfg = continue_config(variant)
    return None if cfg is None else dict(cfg, carry=dict(nothing, **cfg["carry"]))


# The parts of the continue path that act on an algorithm: an on-policy agent has no replay buffer
# and no exploration schedule, so carrying them changes nothing there.
APPLIES = {"dqn": ("optimizer", "exploration", "counters", "replay_buffer"), "rppo": ("optimizer", "counters")}


def recipe_alias(algo: str = "dqn") -> str | None:
    """The plain variant the recipe is on an experiment of ``algo``, when it carries nothing that acts
    there and adds no lever: the same surgery and the same training as that variant, so the study
    uses that variant's runs for it."""
    from .definitions import continue_config

    cfg = continue_config("recipe")
    if cfg["perturb"] is None and not any(v for k, v in cfg["carry"].items() if k in APPLIES[algo]):
        return {"keep": "keep", "preserve": "transfer"}.get(cfg["init"])
    return None


def study_section(exp, runs: dict, root, tag: str):
    """(index line, body lines) for one experiment, or None when it has no study runs."""
    from .definitions import VARIANT_LABEL, continue_config

    if exp.family != "rl":
        return None
    alias = recipe_alias(exp.algo)
    if alias is not None and alias in runs:
        runs = dict(runs, recipe=runs[alias])
    if not (candidates(runs) or _ok(runs.get("recipe", []))):
        return None
    body = [f"### {exp.name}: continuing to train", ""]
    # tuning
    cands = candidates(runs)
    tvars, missing = _tuning_variants(runs)
    tm = {v: _by_seed(runs, v, TUNING_SEEDS, exp.threshold) for v in tvars}
    tseeds = sorted(set.intersection(*[set(m) for m in tm.values()])) if tm else []
    scores = tuning_scores(exp, {v: [r for r in runs[v] if r["seed"] in tseeds] for v in tvars})
    if cands and tseeds:
        body += [f"Tuning seeds {_seeds_txt(tseeds)} (every candidate, transfer, keep and scratch):", "",
                 "| variant | " + " | ".join(t for _, t in METRICS) + " | rule score |",
                 "|---|" + "---|" * (len(METRICS) + 1)]
        for v in tvars:
            vals = [[tm[v][s][k] for s in tseeds] for k, _ in METRICS]
            score = f"{scores[v][0]:+.1f}" if v in scores else ""
            body.append(f"| {VARIANT_LABEL.get(v, v)} (`{v}`) | " + " | ".join(_ci(x) for x in vals)
                        + f" | {score} |")
        body.append("")
        if missing:
            body += [f"No finished tuning seed, so not in the table: {', '.join(f'`{v}`' for v in missing)}.", ""]
        same = _identical(runs, tvars, tseeds)
        if same:
            body += ["Ran identically on every tuning seed (the same surgery result and training): "
                     + "; ".join(" = ".join(f"`{v}`" for v in g) for g in same) + ".", ""]
    # confirmation: on a tuning experiment the seeds the choice never saw; on an experiment that did
    # not tune (held out), every seed, since the choice never saw the experiment at all
    held_out = not cands
    pool = sorted({r["seed"] for r in _ok(runs.get("recipe", []))}) if held_out else CONFIRM_SEEDS
    cm = {v: _by_seed(runs, v, pool, exp.threshold) for v in COMPARED}
    cseeds = sorted(set.intersection(*[set(m) for m in cm.values()]))
    diff_txt = ("n/a", "n/a")
    if cseeds:
        full = held_out or len(cseeds) == len(CONFIRM_SEEDS)
        what = "seeds of an experiment the choice never saw" if held_out else "confirmation seeds"
        body += [f"**Recipe against scratch, {len(cseeds)} {what}** ({_seeds_txt(cseeds)}"
                 f"{'' if full else f'; of the planned {CONFIRM_SEEDS[0]}-{CONFIRM_SEEDS[-1]}, the others did not run'}):",
                 "", "| | " + " | ".join(t for _, t in METRICS) + " |", "|---|" + "---|" * len(METRICS)]
        for v in COMPARED:
            body.append(f"| {v} | " + " | ".join(_ci([cm[v][s][k] for s in cseeds]) for k, _ in METRICS) + " |")
        for a, b in (("recipe", "scratch"), ("recipe", "keep"), ("keep", "scratch")):
            d = [[cm[a][s][k] - cm[b][s][k] for s in cseeds] for k, _ in METRICS]
            body.append(f"| {a} - {b} | " + " | ".join(_ci(x) for x in d) + " |")
            if (a, b) == ("recipe", "scratch"):
                diff_txt = (_ci(d[0]), _ci(d[2]))
        wins = sum(cm["recipe"][s]["mean_all"] > cm["scratch"][s]["mean_all"] for s in cseeds)
        twins = sum(cm["recipe"][s]["train_mean_all"] > cm["scratch"][s]["train_mean_all"] for s in cseeds)
        body += ["", f"The recipe's area beat scratch's in {wins} of {len(cseeds)} seeds (greedy) and "
                     f"{twins} of {len(cseeds)} (training episodes).", ""]
        if alias is not None:
            body += [f"The recipe carries nothing that acts on {exp.algo.upper()} and adds no lever, so here it is "
                     f"the plain `{alias}` variant (the same surgery and training): its rows are `{alias}`'s runs, "
                     f"and recipe - {alias} is zero by construction.", ""]
        png = root / f"{exp.name}{tag}_recipe.png"
        try:
            _plot(exp, runs, cseeds, png, alias)
            body += [f"![{exp.name} recipe](results/{png.name})", ""]
        except Exception as e:  # a plot must not stop the report
            body += [f"(plot failed: {e!r})", ""]
    else:
        body += ["No confirmation seed has all of recipe, scratch and keep: the confirmation did not run "
                 "for this experiment.", ""]
    cfg = continue_config("recipe")
    conf = "scratch,keep" if alias == "keep" else f"recipe,scratch,keep{',' + alias if alias else ''}"
    tune = (f"`python -m experiments --only {exp.name} --seeds 10 --variant "
            f"{','.join(cands + [v for v in PLAIN + ('scratch',) if v in runs])}` (tuning)"
            if cands else "tuning: not run for this experiment (the recipe was chosen on others)")
    confirm = [f"`python -m experiments --only {exp.name}{_seed_args(a, b)} --variant {conf}`"
               for a, b in _ranges(cseeds or ([] if held_out else CONFIRM_SEEDS))]
    body += [f"Commands: {tune}, {', '.join(confirm) or 'none'} (confirmation). Recipe: `{cfg}`.", ""]
    index = (f"| [{exp.name}](#{exp.name}-continuing-to-train) | "
             f"{_seeds_txt(tseeds) if cands else 'none (held out)'} | "
             f"{_seeds_txt(cseeds)} | {diff_txt[0]} | {diff_txt[1]} |")
    return index, body


def _plot(exp, runs, seeds, path, alias=None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for v in ("scratch", "keep", "recipe"):
        if v == alias:   # drawn as the recipe
            continue
        label = f"recipe (= {alias})" if v == "recipe" and alias else v
        rs = [r for r in _ok(runs.get(v, [])) if r["seed"] in seeds]
        if not rs:
            continue
        steps = np.asarray(rs[0]["eval_steps"])
        ys = [np.asarray([np.mean(x) for x in r["eval_returns"]]) for r in rs]
        ys = [y for y in ys if len(y) == len(steps)]
        m = np.mean(ys, axis=0)
        h = 1.96 * np.std(ys, axis=0, ddof=1) / math.sqrt(len(ys)) if len(ys) > 1 else 0 * m
        axes[0].plot(steps, m, color=COLORS[v], lw=2.2, label=f"{label} (n={len(ys)})")
        axes[0].fill_between(steps, m - h, m + h, color=COLORS[v], alpha=0.15)
        grid = np.linspace(0, steps[-1], 41)[1:]
        g = []
        for r in rs:
            ts, tr = np.asarray(r["train_steps"]), np.asarray(r["train_returns"])
            g.append([tr[ts <= x][-10:].mean() if np.any(ts <= x) else np.nan for x in grid])
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                axes[1].plot(grid, np.nanmean(g, axis=0), color=COLORS[v], lw=2.2, label=label)
    axes[0].set_title("greedy return, confirmation seeds (mean, 95% band)")
    axes[1].set_title("training episodes (mean of last 10)")
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.set_ylabel("return")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(f"{exp.title}: recipe against scratch and keep")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
