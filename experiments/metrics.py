"""Per-run metrics: what the report's tables and the study's rule compare."""
from __future__ import annotations

import numpy as np


def rl_metrics(r: dict, threshold: float) -> dict:
    steps = np.asarray(r["eval_steps"], dtype=float)
    ev = np.asarray([np.mean(x) for x in r["eval_returns"]])
    total = steps[-1]
    last = steps >= 0.8 * total
    tr_s = np.asarray(r["train_steps"], dtype=float)
    tr_r = np.asarray(r["train_returns"], dtype=float)
    reach = next((s for s, v in zip(steps, ev) if v >= threshold), None)
    # the same on training episodes: first step where the mean of the last 10 reaches it
    reach_train = None
    for i in range(len(tr_r)):
        if i >= 9 and tr_r[i - 9:i + 1].mean() >= threshold:
            reach_train = float(tr_s[i])
            break
    return {
        "start": float(ev[0]),
        "mean_all": float(ev.mean()),
        "mean_last20": float(ev[last].mean()),
        "final": float(ev[-1]),
        "train_mean_all": float(tr_r.mean()) if len(tr_r) else float("nan"),
        # the same weighted by episode length: the mean over steps, which the many short episodes of
        # an agent exploring at epsilon 1.0 do not pull down as much as they pull down the mean over episodes
        "train_step_weighted": float(np.sum(tr_r * np.diff(tr_s, prepend=0.0)) / tr_s[-1]) if len(tr_r)
        else float("nan"),
        "train_mean_last20": float(tr_r[tr_s >= 0.8 * total].mean()) if np.any(tr_s >= 0.8 * total)
        else float("nan"),
        "steps_to_threshold": None if reach is None else float(reach),
        "steps_to_threshold_train": reach_train,
        "total_steps": float(total),
    }


def sup_metrics(r: dict) -> dict:
    c0, c1 = r["curve"][0], r["curve"][-1]
    out = {"start_loss": c0["loss"], "final_loss": c1["loss"],
           "mean_loss": float(np.mean([c["loss"] for c in r["curve"]])),
           "best_loss": float(min(c["loss"] for c in r["curve"]))}
    if "accuracy" in c1:
        out.update(start_acc=c0["accuracy"], final_acc=c1["accuracy"],
                   mean_acc=float(np.mean([c["accuracy"] for c in r["curve"]])))
    if "mse_per_target" in c1:
        for i, t in enumerate(r.get("targets", [])):
            out[f"final_mse_{t}"] = c1["mse_per_target"][i]
            out[f"start_mse_{t}"] = c0["mse_per_target"][i]
    return out
