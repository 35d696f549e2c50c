"""Point 4 of issue 22 in the campaign: the levers of ``continue_from`` tuned on the first stages,
the chosen one confirmed on stages and seeds it never saw (the rule: experiments/campaign_rule.py),
and their tables for RESULTS.md."""
from __future__ import annotations

from .campaign_env import LEVER_PREFIX, LEVERS, STAGES, Split
from .campaign_rule import WORST_DROP_GOAL, cases, pays, rank, summary
from .common import fmt_ci, mean_ci


def tuning(runs: dict, budget: dict, split: Split) -> dict[str, dict]:
    """Each lever's summary on the tuning cases (only levers with every case run)."""
    want = len(split.tune_stages) * len(split.tune_seeds)
    out = {}
    for name in LEVERS:
        pairs = cases(runs, LEVER_PREFIX + name, split.tune_stages, split.tune_seeds)
        if len(pairs) == want:
            out[name] = summary(pairs, budget)
    return out


def chosen(runs: dict, budget: dict, split: Split) -> str | None:
    """The lever to confirm, once every lever's tuning cases ran (None before)."""
    t = tuning(runs, budget, split)
    return rank(t)[0] if len(t) == len(LEVERS) else None


def _ci(vals: list[float], d: int = 1) -> str:
    m, h, _ = mean_ci(vals)
    return fmt_ci(m, h, d)


def _settings(name: str) -> str:
    return ", ".join(f"{k}={v}" for k, v in LEVERS[name].items())


def tuning_lines(runs: dict, budget: dict, split: Split) -> list[str]:
    t = tuning(runs, budget, split)
    if not t:
        return []
    first = next(iter(t.values()))
    n = first["n"]
    base = summary([(a, a) for a, _ in cases(runs, LEVER_PREFIX + next(iter(t)), split.tune_stages,
                                                   split.tune_seeds)], budget)
    stages = ", ".join(STAGES[k].name for k in split.tune_stages)
    lines = [f"Tuning: stages {stages}, seeds {', '.join(map(str, split.tune_seeds))} ({n} cases), each lever "
             "a branch from the chain's pre-surgery agent for the stage's budget, paired with the chain's run "
             "(the default).", "",
             "| lever (continue_from keywords) | collapses | worst - before, first 10% | worst - before, whole "
             "stage | greedy area | length-weighted training return | score - default's (paired) |",
             "|---|---|---|---|---|---|---|",
             f"| default (preserving surgery, fresh optimiser) | {base['collapses']} of {n} | {_ci(base['drop'])} "
             f"| {_ci(base['drop_all'])} | {_ci(base['area'])} | {_ci(base['train'])} | 0 |"]
    order = rank(t)
    for name in order:
        s = t[name]
        lines.append(f"| {name} ({_settings(name)}) | {s['collapses']} of {n} | {_ci(s['drop'])} | "
                     f"{_ci(s['drop_all'])} | {_ci(s['area'])} | {_ci(s['train'])} | "
                     f"{fmt_ci(s['d_mean'], s['d_half'], 1)} |")
    lines += ["", f"Chosen by the rule (fewest collapses, then the highest mean score difference): **{order[0]}**"
              + ("" if len(t) == len(LEVERS) else " (not every lever's tuning ran)") + ".", ""]
    return lines


def confirm_lines(runs: dict, budget: dict, split: Split) -> list[str]:
    name = chosen(runs, budget, split)
    if name is None:
        return []
    pairs = cases(runs, LEVER_PREFIX + name, split.confirm_stages, split.confirm_seeds)
    if not pairs:
        return [f"Confirmation of {name}: not run.", ""]
    s = summary(pairs, budget)
    want = len(split.confirm_stages) * len(split.confirm_seeds)
    base = summary([(a, a) for a, _ in pairs], budget)
    stages = ", ".join(STAGES[k].name for k in split.confirm_stages)
    lines = [f"Confirmation: stages {stages}, seeds {', '.join(map(str, split.confirm_seeds))} ({s['n']} of "
             f"{want} cases ran), never used in the tuning.", "",
             "| | collapses | worst - before, first 10% | worst - before, whole stage | greedy area | "
             "length-weighted training return |", "|---|---|---|---|---|---|",
             f"| default | {base['collapses']} of {s['n']} | {_ci(base['drop'])} | {_ci(base['drop_all'])} | "
             f"{_ci(base['area'])} | {_ci(base['train'])} |",
             f"| {name} ({_settings(name)}) | {s['collapses']} of {s['n']} | {_ci(s['drop'])} | "
             f"{_ci(s['drop_all'])} | {_ci(s['area'])} | {_ci(s['train'])} |", "",
             f"Score, {name} - default (paired): {fmt_ci(s['d_mean'], s['d_half'], 1)}. "
             + (f"By the rule it pays: {name} is the lever to use with PPO "
                f"(`load_weights(new, result, continue_from=old, {_settings(name)})`); the levers stay opt-in in "
                "`continue_from`, and the surgery's own default (preserve) is unchanged."
                if pays(s) and s["n"] == want
                else "By the rule it does not pay" + ("" if s["n"] == want else " (yet: not every case ran)")
                + ": the default (no lever) stays."),
             f"A collapse: the worst greedy point in the first 10% of the stage (at least its first update) more "
             f"than {WORST_DROP_GOAL:.0%} of |before| below the pre-surgery return.", ""]
    return lines


def confirm_summary(runs: dict, budget: dict, split: Split) -> str | None:
    """One line for the section's summary: the chosen lever's confirmation against the default."""
    name = chosen(runs, budget, split)
    pairs = cases(runs, LEVER_PREFIX + name, split.confirm_stages, split.confirm_seeds) if name else []
    if not pairs:
        return None
    s = summary(pairs, budget)
    return (f"on the {s['n']} confirmation cases it collapsed at {s['collapses']} against the default's "
            f"{s['default_collapses']}, score {fmt_ci(s['d_mean'], s['d_half'], 1)} (paired): "
            + ("by the rule it pays." if pays(s) else "by the rule it does not pay."))
