"""The surgery campaign (issue 22) end to end on its tiny budget, one seed, in a temporary results
folder: every run cached, the report's tables, and the preserving surgery's promise on the fixed
evaluation episodes.

Slow (about 17 s of CPU): the campaign's 21 runs train small PPO agents and run a surgery at each
stage; the module's fixture runs them once, so the file runs on one worker (tests/conftest.py's
ONE_WORKER; before, each worker ran the fixture for its share of the tests: 32 s)."""
from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp("campaign_results")
    mp = pytest.MonkeyPatch()
    mp.setenv("ONNX_SURGERY_EXPERIMENTS_RESULTS", str(root))
    try:
        from experiments.campaign import campaign_tasks, confirm_when_tuned, main, run_campaign, tasks_for
        from experiments.campaign_env import SMOKE_TAG

        lines: list[str] = []
        results = run_campaign([0], smoke=True, jobs=1, log=lines.append)
        again: list[str] = []
        run_campaign([0], smoke=True, jobs=1, log=again.append)
        lever_log: list[str] = []
        levers = run_campaign([0], smoke=True, jobs=1, log=lever_log.append, tasks=campaign_tasks([0], True),
                              then=confirm_when_tuned([0], True))
        assert main(["--smoke", "--seeds", "1", "--report-only"]) == 0
    finally:
        mp.undo()
    return dict(root=root, results=results, lines=lines, again=again, tasks=tasks_for([0]), tag=SMOKE_TAG,
                levers=levers, lever_log=lever_log)


def test_every_run_succeeded_was_cached_and_resumes(campaign):
    bad = [(r["stage"], r["variant"], r.get("error")) for r in campaign["results"] if r["status"] != "ok"]
    assert not bad, bad
    assert len(campaign["results"]) == len(campaign["tasks"]) == 6 + 2 * 5 + 4 + 1
    runs = sorted(p for p in (campaign["root"] / "runs" / f"campaign{campaign['tag']}").glob("stage*/*/seed0.json")
                  if not p.parent.name.startswith("lever-")      # the levers' runs: the test below
                  and not (p.parent.name == "scratch" and p.parent.parent.name.startswith("stage5")))
    assert len(runs) == len(campaign["tasks"])
    assert campaign["again"] == ["all runs cached"]


def test_the_surgery_preserves_the_greedy_return(campaign):
    """Just after each surgery the agent takes the pre-surgery agent's actions on the fixed episodes:
    the same greedy return (the added layer after a Tanh preserves only approximately)."""
    by = {(r["stage"], r["variant"]): r for r in campaign["results"]}
    for k in range(1, 6):
        r = by[(k, "surgery")]
        before, after = np.mean(r["pre_eval"]), np.mean(r["eval_returns"][0])
        assert r["pre_eval"] == by[(k - 1, "surgery")]["eval_returns"][-1]
        if r["stage_name"] == "deep":
            assert r["surgery"]["max_abs_diff"] < 0.5
        else:
            assert r["surgery"]["preserved"] is True
            assert after == pytest.approx(before, abs=1e-6), r["stage_name"]


def test_report_has_a_row_per_stage_and_the_plot(campaign):
    md = (campaign["root"] / f"campaign{campaign['tag']}.md").read_text()
    assert (campaign["root"] / f"campaign{campaign['tag']}.png").stat().st_size > 1000
    for name in ("legs", "combo", "wide", "deep", "prev"):
        assert sum(line.startswith(f"| {i} {name}") for i in range(1, 6) for line in md.splitlines()) == 3, name
    assert "campaign - rerun (paired)" in md and "Against the goals" in md


def test_keep_is_not_run_again_where_it_makes_the_surgery_weights(campaign):
    """Where keep and preserve make the same weights (the added actions, the added layer), keep's run
    is the chain's own (same weights, init and env seeds), copied, not trained again."""
    by = {(r["stage"], r["variant"]): r for r in campaign["results"]}
    same = [k for k in range(1, 6) if by[(k, "keep")]["same_as_surgery"]]
    assert same == [2, 4], same   # the added inputs (legs, sensor) and the widening start differently
    for k in same:
        assert by[(k, "keep")]["eval_returns"] == by[(k, "surgery")]["eval_returns"][:2]


def test_levers_tuned_then_the_chosen_one_confirmed(campaign):
    """Point 4: every lever's tuning runs (stages 1-2) after the campaign's, then the chosen lever's
    confirmation (stages 3-5) added once the tuning is done; each lever run records what it carried."""
    from experiments.campaign_env import LEVERS

    levers = [r for r in campaign["levers"] if r["variant"].startswith("lever-")]
    assert [(r["stage"], r["variant"]) for r in campaign["levers"] if r not in levers] == [(5, "scratch")]
    got = [(r["stage"], r["variant"], r["status"]) for r in levers]
    assert all(st == "ok" for _, _, st in got), campaign["levers"]
    tuned = sorted((k, v) for k, v, _ in got if k in (1, 2))
    assert tuned == sorted((k, "lever-" + n) for k in (1, 2) for n in LEVERS)
    confirmed = {v for k, v, _ in got if k >= 3}
    assert len(confirmed) == 1 and sorted(k for k, _, _ in got if k >= 3) == [3, 4, 5]
    assert "3 runs added" in campaign["lever_log"]
    for r in levers:
        name = r["variant"].removeprefix("lever-")
        assert r["lever"] == LEVERS[name]
        assert ("optimizer" in r["carried"]) == (name == "optimizer")
        assert ("warmup" in r["carried"]) == (name != "optimizer")
        assert len(r["eval_returns"]) == 2 and len(r["train_lengths"]) == len(r["train_returns"])
    md = (campaign["root"] / f"campaign{campaign['tag']}.md").read_text()
    assert "Point 4" in md and "Chosen by the rule" in md and "Confirmation:" in md
