"""Per SB3 algorithm and policy family: a surgery that adds an observation feature, image channel or
Dict key (and a Box action dimension), and the differences it leaves.

    PYTHONPATH=. python scripts/sb3_matrix.py [--image 84] [--dynamo]

Prints one row per case: the tool's verification (max abs diff on shared units), our own onnxruntime
comparison of the old graph and the result on shared inputs, and the loaded agent's own forward pass
against the old agent's (Q-values / critic values / values, and whether predict(deterministic=True)
agrees). The builders are the ones of tests/test_sb3_surgery.py; images are --image pixels square."""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]
warnings.filterwarnings("ignore")

import onnx_surgery  # noqa: E402
import test_sb3_surgery as T  # noqa: E402
from onnx_surgery.converters import sb3 as cs  # noqa: E402


def max_diff(a: dict, b: dict) -> float:
    worst = 0.0
    for name, ref in a.items():
        got = np.asarray(b[name])
        ref = np.asarray(ref)
        if ref.ndim and got.shape[-1] != ref.shape[-1]:
            got = got[..., :ref.shape[-1]]
        if name == "action" and ref.dtype.kind in "iu":
            continue
        worst = max(worst, float(np.abs(got.astype(np.float64) - ref).max()))
    return worst


def case(name: str, policy: str, size: int, dynamo: bool) -> str:
    discrete = name in T.DISCRETE
    act_old, act_new = (T.spaces.Discrete(2),) * 2 if discrete else (T.vec(1), T.vec(2))
    obs_old, obs_new = T.OBS[policy]
    if policy == "CnnPolicy":
        obs_old, obs_new = (T.spaces.Box(0, 255, (size, size, c), np.uint8) for c in (3, 4))
    start = time.perf_counter()
    old = T.build(name, policy, obs_old, act_old, seed=0)
    new = T.build(name, policy, obs_new, act_new, seed=1)
    old_model, new_model = cs.export(old, dynamo=dynamo), cs.export(new, dynamo=dynamo)
    result = onnx_surgery.surgery(old_model, new_model)
    rng = np.random.default_rng(2)
    o_old = T.sample(old.observation_space, 16, rng)
    o_new = T.widen(o_old, new.observation_space)
    a_old, a_new = (None, None) if name not in T.OFF_POLICY_AC else T.actions_pair(1, 2, 16, rng)
    extra_old = {"actions": a_old} if a_old is not None else {}
    extra_new = {"actions": a_new} if a_new is not None else {}
    g_old = T.run(old_model, {**T.feeds(o_old), **extra_old, **T._states(old_model, o_old)})
    g_new = T.run(result.model, {**T.feeds(o_new), **extra_new, **T._states(result.model, o_new)})
    cs.load_weights(new, result.model)
    ag_old = T.agent_outputs(old, o_old, a_old)
    ag_new = T.agent_outputs(new, o_new, a_new)
    act_o, act_n = np.asarray(ag_old["action"]), np.asarray(ag_new["action"])
    if act_n.ndim == 2 and act_n.shape[1] != act_o.shape[1]:
        act_n = act_n[:, :act_o.shape[1]]
    agree = np.allclose(act_o, act_n, atol=1e-5)
    new.learn(total_timesteps=16)
    v = result.verification
    return (f"| {name} | {policy} | {'yes' if v.preserved else 'NO'} | {v.max_abs_diff:.2g} | "
            f"{max_diff(g_old, g_new):.2g} | {max_diff(ag_old, ag_new):.2g} | {'yes' if agree else 'NO'} | "
            f"{time.perf_counter() - start:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--image", type=int, default=84, help="image side for CnnPolicy (36 is NatureCNN's minimum)")
    ap.add_argument("--dynamo", action="store_true", help="the dynamo exporter (default: legacy)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| algorithm | policy | preserved | verification max diff | own onnxruntime max diff | "
          "agent Q/critic/value max diff | predict agrees | seconds |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for policy in T.OBS:
        for name in T.ALGOS:
            print(case(name, policy, args.image, args.dynamo), flush=True)


if __name__ == "__main__":
    main()
