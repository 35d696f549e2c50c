"""Plots in the paper's style and RESULTS.md, generated from the cached runs."""
from __future__ import annotations

import datetime
import json
import math
from pathlib import Path

import numpy as np

from .campaign_report import section as campaign_section
from .common import COLORS, DEFAULT_SEEDS, HERE, fmt_ci, mean_ci, read_json, results_root, scale_tag
from .metrics import rl_metrics, sup_metrics

def load_runs(name: str, tag: str, variants=None) -> dict[str, list[dict]]:
    from .definitions import same_settings

    root = results_root() / "runs" / f"{name}{tag}"
    out: dict[str, list[dict]] = {}
    if not root.exists():
        return out
    for vdir in sorted(root.iterdir()):
        if not vdir.is_dir():
            continue
        runs = []
        for p in sorted(vdir.glob("seed*.json"), key=lambda p: int(p.stem[4:])):
            try:
                r = read_json(p)
            except Exception:
                continue
            if same_settings(name, r):
                runs.append(r)
        if runs and (variants is None or variants == "all" or vdir.name in variants):
            out[vdir.name] = runs
    if variants == "all":
        return out
    # Only seeds that every variant has reached (an interrupted run leaves
    # some seeds with only part of their variants; comparisons need all).
    if out:
        complete = set.intersection(*[{r["seed"] for r in rs} for rs in out.values()])
        out = {v: [r for r in rs if r["seed"] in complete] for v, rs in out.items()}
    return out


def _ok(runs):
    return [r for r in runs if r.get("status") == "ok"]


# ---------------------------------------------------------------- plots


def _draw_order(exp) -> list[str]:
    """Transfer drawn last, on top (keep often coincides with it)."""
    return [v for v in exp.variants if v != "transfer"] + [v for v in exp.variants if v == "transfer"]


def _plot_rl(exp, runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .definitions import VARIANT_LABEL

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for v in _draw_order(exp):
        rs = _ok(runs.get(v, []))
        if not rs:
            continue
        col = COLORS[v]
        n = len(rs)
        # left: greedy evaluation
        steps = np.asarray(rs[0]["eval_steps"])
        curves = []
        for r in rs:
            y = np.asarray([np.mean(x) for x in r["eval_returns"]])
            if len(y) == len(steps):
                curves.append(y)
            axes[0].plot(r["eval_steps"], y, color=col, alpha=0.25, lw=0.8)
        if curves:
            axes[0].plot(steps, np.mean(curves, axis=0), color=col, lw=2.2,
                         label=f"{VARIANT_LABEL[v]} (n={n})")
        # right: training-episode returns, mean of the last 10 episodes on a grid
        total = rs[0]["eval_steps"][-1]
        grid = np.linspace(0, total, 41)[1:]
        gcurves = []
        for r in rs:
            ts, tr = np.asarray(r["train_steps"]), np.asarray(r["train_returns"])
            y = np.full(len(grid), np.nan)
            for i, g in enumerate(grid):
                m = ts <= g
                if m.any():
                    y[i] = tr[m][-10:].mean()
            gcurves.append(y)
            axes[1].plot(grid, y, color=col, alpha=0.25, lw=0.8)
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                axes[1].plot(grid, np.nanmean(gcurves, axis=0), color=col, lw=2.2,
                             label=VARIANT_LABEL[v])
    axes[0].set_title("greedy return (fixed evaluation episodes)")
    axes[1].set_title("training episodes (mean of last 10, with exploration)")
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.set_ylabel("return")
        ax.grid(alpha=0.3)
    axes[0].axhline(exp.threshold, color="grey", ls=":", lw=1)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(exp.title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot_sup(exp, runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .definitions import VARIANT_LABEL

    has_acc = exp.kind != "regression"
    panels = ["loss", "accuracy"] if has_acc else ["loss", "mse0", "mse1"]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.2))
    for v in _draw_order(exp):
        rs = _ok(runs.get(v, []))
        if not rs:
            continue
        col = COLORS[v]
        for ax, key in zip(axes, panels):
            xs = np.asarray([c["epoch"] for c in rs[0]["curve"]])
            ys = []
            for r in rs:
                if key.startswith("mse"):
                    k = int(key[-1])
                    if k >= len(r["curve"][0]["mse_per_target"]):
                        continue
                    y = [c["mse_per_target"][k] for c in r["curve"]]
                else:
                    y = [c[key] for c in r["curve"]]
                ax.plot([c["epoch"] for c in r["curve"]], y, color=col, alpha=0.25, lw=0.8)
                if len(y) == len(xs):
                    ys.append(y)
            if ys:
                ax.plot(xs, np.mean(ys, axis=0), color=col, lw=2.2,
                        label=f"{VARIANT_LABEL[v]} (n={len(rs)})")
    titles = {"loss": "test loss", "accuracy": "test accuracy",
              "mse0": "test MSE: sale price (standardised)",
              "mse1": "test MSE: living area m² (standardised)"}
    for ax, key in zip(axes, panels):
        ax.set_title(titles[key])
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
        if key != "accuracy":
            ax.set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.suptitle(exp.title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------- tables


def _ci(vals, digits=1):
    m, h, n = mean_ci(vals)
    return fmt_ci(m, h, digits)


def _rl_table(exp, runs: dict) -> tuple[list[str], dict]:
    from .definitions import VARIANT_LABEL

    on = "greedy" if exp.primary == "greedy" else "10-episode training mean"
    lines = [
        f"| variant | seeds | greedy return at step 0 | mean greedy return over training | "
        f"over last 20% of steps | training-episode return, all | training-episode return, "
        f"last 20% | reached {exp.threshold:g} ({on}; seeds, mean steps) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    summary = {}
    for v in exp.variants:
        rs = _ok(runs.get(v, []))
        failed = len(runs.get(v, [])) - len(rs)
        if not rs:
            lines.append(f"| {VARIANT_LABEL[v]} | 0 | {_why_missing(runs.get(v, []))} | | | | | |")
            continue
        ms = [rl_metrics(r, exp.threshold) for r in rs]
        rkey = "steps_to_threshold" if exp.primary == "greedy" else "steps_to_threshold_train"
        reached = [m[rkey] for m in ms if m[rkey] is not None]
        reach = f"{len(reached)}/{len(ms)}" + (f", {np.mean(reached):.0f}" if reached else "")
        summary[v] = {k: mean_ci([m[k] for m in ms]) for k in
                      ("start", "mean_all", "mean_last20", "train_mean_all", "train_mean_last20")}
        summary[v]["raw"] = ms
        lines.append(
            f"| {VARIANT_LABEL[v]} | {len(rs)}{f' (+{failed} failed)' if failed else ''} | "
            f"{_ci([m['start'] for m in ms])} | {_ci([m['mean_all'] for m in ms])} | "
            f"{_ci([m['mean_last20'] for m in ms])} | {_ci([m['train_mean_all'] for m in ms])} | "
            f"{_ci([m['train_mean_last20'] for m in ms])} | {reach} |")
    return lines, summary


def _sup_table(exp, runs: dict) -> tuple[list[str], dict]:
    from .definitions import VARIANT_LABEL

    if exp.kind == "regression":
        head = ("| variant | seeds | test MSE at start | final test MSE (both targets) | "
                "final MSE sale price | final MSE living area | mean test MSE over training |")
    else:
        head = ("| variant | seeds | test accuracy at start | final test loss | final test accuracy | "
                "mean test accuracy over training | best test loss |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    summary = {}
    for v in exp.variants:
        rs = _ok(runs.get(v, []))
        if not rs:
            lines.append(f"| {VARIANT_LABEL[v]} | 0 | {_why_missing(runs.get(v, []))} | | | | |")
            continue
        ms = [sup_metrics(r) for r in rs]
        summary[v] = {k: mean_ci([m.get(k, float('nan')) for m in ms]) for k in ms[0]}
        summary[v]["raw"] = ms
        if exp.kind == "regression":
            area = [m.get("final_mse_total_living_area_m2", float("nan")) for m in ms]
            lines.append(
                f"| {VARIANT_LABEL[v]} | {len(rs)} | {_ci([m['start_loss'] for m in ms], 3)} | "
                f"{_ci([m['final_loss'] for m in ms], 3)} | "
                f"{_ci([m['final_mse_sale_price'] for m in ms], 3)} | "
                f"{_ci(area, 3) if not all(math.isnan(a) for a in area) else '(not an output)'} | "
                f"{_ci([m['mean_loss'] for m in ms], 3)} |")
        else:
            lines.append(
                f"| {VARIANT_LABEL[v]} | {len(rs)} | {_ci([m['start_acc'] for m in ms], 3)} | "
                f"{_ci([m['final_loss'] for m in ms], 3)} | {_ci([m['final_acc'] for m in ms], 3)} | "
                f"{_ci([m['mean_acc'] for m in ms], 3)} | {_ci([m['best_loss'] for m in ms], 3)} |")
    return lines, summary


def _first_error(runs):
    for r in runs:
        if r.get("status") != "ok":
            return (r.get("error") or "?").replace("|", "/").replace("\n", " ")[:160]
    return "not run"


def _why_missing(runs) -> str:
    err = _first_error(runs)
    return "not run at these settings" if err == "not run" else f"failed: {err}"


def _compare(exp, summary: dict, runs: dict | None = None) -> str:
    """One generated sentence: transfer against scratch, with the CIs."""
    if "transfer" not in summary or "scratch" not in summary:
        missing = [v for v in ("transfer", "scratch") if v not in summary]
        why = "; ".join(f"{v}: {_why_missing((runs or {}).get(v, []))}" for v in missing)
        return f"No comparison: {', '.join(missing)} has no finished run here ({why})."
    if exp.family == "rl" and exp.primary == "train":
        key, what, better = "train_mean_all", "mean training-episode return", 1
    elif exp.family == "rl":
        key, what, better = "mean_all", "mean greedy return over training", 1
    elif exp.kind == "regression":
        key, what, better = "final_loss", "final test MSE", -1
    else:
        key, what, better = "final_acc", "final test accuracy", 1
    (mt, ht, _), (ms, hs, _) = summary["transfer"][key], summary["scratch"][key]
    diff = mt - ms
    sep = (not math.isnan(ht) and not math.isnan(hs)) and (abs(diff) > ht + hs)
    verdict = "beat" if diff * better > 0 else "did not beat"
    strength = "the 95% intervals do not overlap" if sep else "the 95% intervals overlap"
    if exp.family == "rl":
        k2 = "mean_last20" if exp.primary == "greedy" else "train_mean_last20"
        (a, _, _), (b, _, _) = summary["transfer"][k2], summary["scratch"][k2]
        extra = f"; over the last 20% of steps {a:.1f} against {b:.1f}"
    else:
        k2 = "mean_loss" if exp.kind == "regression" else "mean_acc"
        (a, _, _), (b, _, _) = summary["transfer"][k2], summary["scratch"][k2]
        extra = f"; averaged over the training curve {a:.3g} against {b:.3g}"
    return (f"Transfer {verdict} scratch on {what}: {mt:.3g} against {ms:.3g} "
            f"({'+' if diff >= 0 else ''}{diff:.3g}; {strength}){extra}.")


def _check_lines(exp, runs: dict) -> list[str]:
    """What the surgery reported, and whether transfer started where old ended."""
    out = []
    for v in ("transfer", "keep"):
        rs = _ok(runs.get(v, []))
        if not rs:
            continue
        diffs = [r.get("surgery", {}).get("max_abs_diff") for r in rs]
        diffs = [d for d in diffs if isinstance(d, (int, float))]
        pres = [r.get("surgery", {}).get("preserved") for r in rs]
        txt = f"- `{v}` (init={rs[0].get('surgery', {}).get('init')}, new_units=" \
              f"{rs[0].get('surgery', {}).get('new_units')}): onnx-surgery verification max |diff| "
        txt += f"{max(diffs):.2g}" if diffs else "n/a"
        txt += f", preserved={sum(bool(p) for p in pres)}/{len(pres)}"
        if exp.family == "rl":
            chk = [r.get("check", {}) for r in rs]
            qd = [c["q_max_abs_diff_shared"] for c in chk if "q_max_abs_diff_shared" in c]
            ag = [c["greedy_action_agreement"] for c in chk if "greedy_action_agreement" in c]
            if qd:
                txt += f"; our torch check: max |Q diff| on shared observations {max(qd):.2g}, " \
                       f"greedy-action agreement {np.mean(ag):.3f}"
            same = [np.allclose(np.mean(r["eval_returns"][0]), np.mean(r["old_final_eval"]))
                    for r in rs if "old_final_eval" in r]
            if same:
                txt += f"; first greedy evaluation equal to the old model's in {sum(same)}/{len(same)} seeds"
        else:
            olds = {r["seed"]: r for r in _ok(runs.get("old", []))}
            key = "accuracy" if exp.kind != "regression" else None
            eq = []
            for r in rs:
                o = olds.get(r["seed"])
                if o is None:
                    continue
                if key:
                    eq.append(abs(r["curve"][0][key] - o["curve"][-1][key]) < 1e-6)
                else:
                    eq.append(abs(r["curve"][0]["mse_per_target"][0] - o["curve"][-1]["mse_per_target"][0])
                              < 1e-4)
            if eq and exp.name != "mnist":
                txt += f"; first test evaluation equal to the old model's final one in {sum(eq)}/{len(eq)} seeds"
        out.append(txt)
    tr = {r["seed"]: r for r in _ok(runs.get("transfer", []))}
    kp = {r["seed"]: r for r in _ok(runs.get("keep", []))}
    common = sorted(set(tr) & set(kp))
    key = "eval_returns" if exp.family == "rl" else "curve"
    if common and all(tr[s_][key] == kp[s_][key] for s_ in common):
        out.append("- `keep` and `transfer` ran identically in every seed: this surgery leaves "
                   "nothing that the two strategies treat differently (plotted on top of each other).")
    rs = _ok(runs.get("naive", []))
    if rs and "naive" in rs[0]:
        out.append(f"- `naive` copied {rs[0]['naive']['copied']}; kept fresh {rs[0]['naive']['skipped']}")
    return out


def write_report(scale: float = 1.0, argv_for_report=None) -> Path:
    from .definitions import EXPERIMENTS, VARIANT_LABEL

    tag = scale_tag(scale)
    root = results_root()
    root.mkdir(parents=True, exist_ok=True)
    md = [
        "# Reproducing Canal and Taschin (2020) with onnx-surgery",
        "",
        "Generated by `python -m experiments` from the cached runs under "
        f"`experiments/results/runs/`{' (budget scale ' + format(scale, 'g') + ')' if tag else ''}; "
        "do not edit by hand.",
        "",
        "The paper is \"Neural Network Surgery in Deep Reinforcement Learning\" (Oleguer Canal, Federico "
        "Taschin, May 2020). Its public write-up gives curves, not tables: where the column says "
        "*paper* we quote what it states; its report's numbers were not available offline here.",
        "",
        "Variants, the same for every experiment (same epochs or steps and optimiser for all):",
        "",
    ]
    md += [f"- **{k}** ({COLORS[k].replace('tab:', '')}): {v}" for k, v in VARIANT_LABEL.items()]
    md += [
        "",
        "`transfer` and `keep` go through the public API only: the converters export both models to "
        "ONNX with unit ids, `onnx_surgery.surgery(old, new, init=...)` makes the new model, the "
        "converters load it back (`experiments/surgery_step.py`). `naive` copies every state_dict "
        "entry whose name and shape are unchanged (what `load_state_dict(strict=False)` / SB3 "
        "`set_parameters(exact_match=False)` users do once the mismatching tensors are dropped).",
        "",
        "Greedy return: the deterministic policy on the same fixed evaluation episodes (env seeds "
        "10000+i) at every evaluation point, so an old and a transferred model that take the same "
        "actions score the same. ± is the half-width of a 95% t interval across seeds.",
        "",
        "## Commands",
        "",
        "```",
        f"python -m experiments                       # all, {DEFAULT_SEEDS} seeds (0..{DEFAULT_SEEDS - 1}; 5 for "
        f"lunar_actions and cartpole_lstm), 2 jobs",
        "python -m experiments --only cartpole_obs --seeds 20",
        "python -m experiments --smoke               # tiny budgets, cached apart",
        "python -m experiments --report-only         # plots and this file from the cache",
        "python -m experiments.dqn_search            # the DQN hyper-parameter search",
        "```",
        "",
    ]
    total_seconds = 0.0
    cpu_seconds, cpu_runs, n_runs = 0.0, 0, 0
    index = ["## Summary", "", "| experiment | seeds | transfer against scratch |", "|---|---|---|"]
    body = []
    study_index, study_body, study_missing = [], [], []
    for name, exp in EXPERIMENTS.items():
        runs = load_runs(name, tag, variants=list(exp.variants))
        if not runs:
            continue
        from .study import study_section

        st = study_section(exp, load_runs(name, tag, variants="all"), root, tag)
        if st is not None:
            study_index.append(st[0])
            study_body += st[1]
        elif exp.family == "rl":
            study_missing.append(name)
        for rs in runs.values():
            total_seconds += sum(r.get("seconds", 0.0) for r in rs)
            n_runs += len(rs)
            for r in rs:
                if "cpu_seconds" in r:
                    cpu_seconds += r["cpu_seconds"]
                    cpu_runs += 1
        png = root / f"{name}{tag}.png"
        try:
            (_plot_rl if exp.family == "rl" else _plot_sup)(exp, runs, png)
            img = f"![{name}](results/{png.name})"
        except Exception as e:  # a plot must not stop the report
            img = f"(plot failed: {e!r})"
        table, summary = (_rl_table if exp.family == "rl" else _sup_table)(exp, runs)
        seeds = sorted({r["seed"] for rs in runs.values() for r in rs})
        cmp = _compare(exp, summary, runs)
        index.append(f"| [{name}](#{name}) | {len(seeds)} | {cmp} |")
        body += [f"## {name}", "", f"**{exp.title}**", "",
                 f"*Paper:* {exp.paper}", ""]
        body += table
        body += ["", f"*Ours:* {cmp}", ""]
        if exp.notes:
            body += [f"*Where ours differ and why:* {exp.notes}", ""]
        body += _check_lines(exp, runs)
        body += ["", f"Seeds {seeds[0]}..{seeds[-1]}; command `python -m experiments --only {name}"
                     f"{' --seeds ' + str(len(seeds)) if len(seeds) != exp.default_seeds else ''}"
                     f"{' --budget-scale ' + format(scale, 'g') if tag else ''}`.", "",
                 "Hyper-parameters: `" + json.dumps(exp.hparams(), default=str) + "`", "", img, ""]
    md += index + [""]
    if not tag:   # the campaign (issue 22) has its own runner and one budget
        md += campaign_section()
    if study_index:
        from .study import study_intro

        from .study import choose, config_of, recipe_alias

        md += study_intro() + study_index + [""]
        if study_missing:
            md += [f"Not run (neither tuning nor confirmation): {', '.join(study_missing)}. The recipe is "
                   "measured on the experiments in the table only.", ""]
        winner, lines = choose({n: load_runs(n, tag, variants="all") for n, e in EXPERIMENTS.items()
                                if e.family == "rl"})
        if winner is not None:
            from .definitions import continue_config

            md += lines
            follows = config_of(winner) == continue_config("recipe")
            md += [f"The rule picks `{winner}`; the continue path's default "
                   + ("is that configuration." if follows else
                      f"is NOT that configuration (it is `{continue_config('recipe')}`, "
                      f"{'the plain `' + recipe_alias() + '`' if recipe_alias() else 'no plain variant'}): "
                      "the study and the default disagree."), ""]
        md += study_body
    md += body
    search_md = root / "dqn_search.md"
    md += ["## DQN hyper-parameters: how they were chosen", ""]
    from .definitions import DQN_CARTPOLE

    md += ["SB3's DQN defaults (learning_starts 100, train_freq 4 with 1 gradient step, "
           "target_update_interval 10000, exploration over 10% of 1M steps) do not learn CartPole in "
           "8000 steps. `python -m experiments.dqn_search` ran the candidates below (buffer 10000, "
           "batch 64, gamma 0.99 throughout) on four of the paper's CartPole networks (Input(2) and "
           "Input(4) with 16 hidden units, 4+4, and 8), 3 seeds each, 8000 steps, scoring the greedy "
           "return on 5 fixed episodes every 500 steps. A first round (A-H) showed that more "
           "gradient steps per environment step matter most (F: one env step, two gradient steps); "
           "a second round varied the target update around F (I); F and I tie, F was kept. The "
           "chosen settings, used for every variant of every CartPole experiment and for Acrobot: `"
           + json.dumps(DQN_CARTPOLE) + "`. LunarLander uses RL-Zoo-like settings (not searched) "
           "and RecurrentPPO the settings in its section. The search ran on a machine shared with "
           "other jobs, so its s/run column is inflated.", ""]
    if search_md.exists():
        md += [search_md.read_text().split("\n", 2)[2], ""]
    md += ["## Timing", "",
           f"{n_runs} runs; sum of their wall-clock times {total_seconds / 60:.1f} minutes (each run "
           "is single-threaded; `--jobs 2` on the 2-core machine runs two at a time)"
           + (f"; CPU time measured for {cpu_runs} of them: {cpu_seconds / 60:.1f} minutes"
              if cpu_runs else "") + ". Wall-clock times are inflated when the machine is shared.",
           f"{STAMP_PREFIX}{datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}.", ""]
    out = HERE / ("RESULTS.md" if not tag else f"RESULTS{tag}.md") \
        if results_root() == HERE / "results" else root / "RESULTS.md"
    write_unless_only_stamp_changed(out, "\n".join(md))
    return out


STAMP_PREFIX = "Report written "


def _without_stamp(text: str) -> str:
    return "\n".join(line for line in text.split("\n") if not line.startswith(STAMP_PREFIX))


def write_unless_only_stamp_changed(path: Path, text: str) -> bool:
    """Write ``text`` to ``path`` unless the file already says the same, its time stamp aside.

    RESULTS.md is tracked: a ``--report-only`` run over unchanged results must leave it (and
    ``git status``) untouched. Returns whether the file was written."""
    if path.exists() and _without_stamp(path.read_text()) == _without_stamp(text):
        return False
    path.write_text(text)
    return True
