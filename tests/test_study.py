"""Issue 14: the continue path's default follows the committed study, and a changed experiment
definition is never served from the cache or mixed into the report."""
from __future__ import annotations

import copy


from experiments import study  # noqa: E402
from experiments.definitions import EXPERIMENTS, continue_config, same_settings  # noqa: E402
from experiments.report import load_runs  # noqa: E402


def _all_rl_runs():
    return {n: load_runs(n, "", variants="all") for n, e in EXPERIMENTS.items() if e.family == "rl"}


def test_default_recipe_is_what_the_committed_tuning_runs_choose():
    winner, table = study.choose(_all_rl_runs())
    assert winner is not None, "no tuning runs are committed under experiments/results/runs"
    assert study.config_of(winner) == continue_config("recipe"), (
        f"the study's rule picks {winner!r} ({study.config_of(winner)}) but converters.sb3_continue's "
        f"default is {continue_config('recipe')}")
    assert any(f"`{winner}`" in line for line in table)


def test_rule_picks_the_largest_mean_over_experiments():
    """Two synthetic experiments: a candidate best on one but bad on the other loses to the one that
    is good on both; seeds outside 0-9 (confirmation) never count."""
    def run(exp, v, seed, greedy, train):
        return dict(experiment=exp, variant=v, seed=seed, status="ok", eval_steps=[0, 1],
                    eval_returns=[[greedy], [greedy]], train_steps=[1, 2], train_returns=[train, train])

    def runs(exp, scores):
        out = {}
        for v, (g, t) in scores.items():
            out[v] = [run(exp, v, s, g, t) for s in (0, 1)] + [run(exp, v, 10, 1e6 if v == "cand_a" else 0, 0)]
        return out
    a = runs("cartpole_obs", {"scratch": (10, 10), "keep": (30, 30), "cand_a": (100, 100), "transfer": (0, 0)})
    b = runs("cartpole_units", {"scratch": (10, 10), "keep": (30, 30), "cand_a": (-200, -200), "transfer": (0, 0)})
    winner, _ = study.choose({"cartpole_obs": a, "cartpole_units": b})
    assert winner == "keep"
    winner, _ = study.choose({"cartpole_obs": a})
    assert winner == "cand_a"
    assert study.config_of("keep")["init"] == "keep" and not any(study.config_of("keep")["carry"].values())


def test_a_run_with_other_settings_is_not_cached_nor_reported(tmp_path, monkeypatch):
    monkeypatch.setenv("ONNX_SURGERY_EXPERIMENTS_RESULTS", str(tmp_path))
    from experiments.cli import cached
    from experiments.common import run_path, write_json

    exp = EXPERIMENTS["cartpole_obs"]
    good = dict(experiment=exp.name, variant="scratch", seed=0, status="ok", hparams=exp.hparams(),
                eval_steps=[0], eval_returns=[[1.0]], train_steps=[1], train_returns=[1.0])
    stale = copy.deepcopy(good)
    stale.update(seed=1, hparams=dict(exp.hparams(), steps=exp.steps // 2))
    for r in (good, stale):
        write_json(run_path(exp.name, "scratch", r["seed"], ""), r)
    assert same_settings(exp.name, good) and not same_settings(exp.name, stale)
    assert cached(exp.name, "scratch", 0, "") is not None
    assert cached(exp.name, "scratch", 1, "") is None
    assert [r["seed"] for r in load_runs(exp.name, "", variants="all")["scratch"]] == [0]
