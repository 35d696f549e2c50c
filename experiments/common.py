"""Paths, seeding, JSON caching and small statistics shared by all experiments."""
from __future__ import annotations

import json
import math
import os
import random
import tempfile
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
DEFAULT_SEEDS = 3
# one colour per variant, in the report's plots and the study's
COLORS = {"old": "tab:red", "transfer": "tab:green", "scratch": "tab:blue",
          "keep": "tab:orange", "naive": "tab:purple", "recipe": "black",
          "cand_preserve": "tab:olive", "cand_keep": "tab:brown", "cand_small": "tab:pink",
          "cand_shrink": "tab:cyan", "cand_keep_opt": "tab:gray", "cand_keep_buffer": "gold",
          "cand_keep_explore": "navy"}


def scale_tag(scale: float) -> str:
    """The suffix of a run's directory at a reduced scale ("" at full scale)."""
    return "" if scale == 1.0 else f"@scale{scale:g}"


def results_root() -> Path:
    """Root of the results tree; ``ONNX_SURGERY_EXPERIMENTS_RESULTS`` overrides it
    (the smoke tests write to a temporary folder)."""
    env = os.environ.get("ONNX_SURGERY_EXPERIMENTS_RESULTS")
    return Path(env) if env else RESULTS


def run_path(exp: str, variant: str, seed: int, tag: str = "") -> Path:
    sub = f"{exp}{tag}"
    return results_root() / "runs" / sub / variant / f"seed{seed}.json"


def model_dir(exp: str, seed: int, tag: str = "") -> Path:
    d = results_root() / "models" / f"{exp}{tag}" / f"seed{seed}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(1)


def write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1, default=_default)
    os.replace(tmp, path)


def _default(o):
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)


# Student t 0.975 quantiles for small samples (df 1..30); normal beyond.
_T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
         2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
         2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042]


def mean_ci(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean and half-width of the 95% t confidence interval across seeds."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=float)
    n = len(v)
    if n == 0:
        return float("nan"), float("nan"), 0
    m = float(v.mean())
    if n == 1:
        return m, float("nan"), 1
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    return m, float(t * v.std(ddof=1) / math.sqrt(n)), n


def fmt_ci(m: float, h: float, digits: int = 1) -> str:
    if math.isnan(m):
        return "n/a"
    if math.isnan(h):
        return f"{m:.{digits}f}"
    return f"{m:.{digits}f} ± {h:.{digits}f}"


def fmt_num(x: float | None, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{x:.{digits}g}" if abs(x) < 1e-2 or abs(x) >= 1e4 else f"{x:.{digits}f}"


def first_reaching(steps: Sequence[float], values: Sequence[float], threshold: float) -> float | None:
    for s, v in zip(steps, values):
        if v >= threshold:
            return float(s)
    return None
