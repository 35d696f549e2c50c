"""A picture of a plan: one panel per layer, its weight matrix coloured by where each block came from.

matplotlib is imported only here, only when a picture is asked for (it is not a core dependency)."""

from __future__ import annotations

import os

import numpy as np

from .errors import SurgeryError
from .plan_value import LayerPlan, Plan

COPIED, ZERO, NEW, IDENTITY = 0, 1, 2, 3
COLOURS = ["#2e9d4a", "#d9d9d9", "#4c78c8", "#e8a33d"]
LABELS = ["copied from the old model", "zero (no influence)", "new model's initialisation", "identity (new layer)"]
MAX_SIDE = 160


def block_map(lp: LayerPlan, init: str) -> np.ndarray | None:
    """[out, in] codes for a layer: copied, zero or new initialisation."""
    layer = lp.new
    if layer is None or layer.in_ids is None and lp.in_map is None:
        return None
    n_out = len(layer.out_ids or [])
    n_in = len(layer.in_ids) if layer.in_ids is not None else layer.kind_spec.index_rows(layer)
    if lp.status == "new" or not lp.copy or lp.in_map is None or lp.out_map is None:  # no maps: nothing copied
        grid = np.full((n_out, n_in), NEW)
        if layer.identity:
            grid[:] = ZERO
            k = min(n_out, n_in)
            grid[np.arange(k), np.arange(k)] = IDENTITY
        return grid
    in_ok = lp.in_map >= 0
    out_ok = lp.out_map >= 0
    grid = np.full((n_out, n_in), NEW)
    if init == "preserve" and not layer.kind_spec.reads_indices:
        grid[:, ~in_ok] = ZERO
    grid[np.ix_(out_ok, in_ok)] = COPIED
    return grid


def save_picture(plan: Plan, path: str | os.PathLike[str]) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.colors import ListedColormap
        from matplotlib.patches import Patch
    except ImportError:
        raise SurgeryError("--picture needs matplotlib: pip install matplotlib") from None
    panels: list[tuple[LayerPlan, np.ndarray]] = []
    for lp in plan.layers:
        g = block_map(lp, plan.init) if lp.status != "removed" else None
        if g is not None and g.size:
            panels.append((lp, g))
    if not panels:
        raise SurgeryError("--picture: the plan has no layer to draw")
    cols = min(4, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows + 0.8), squeeze=False)
    cmap = ListedColormap(COLOURS)
    for ax, (lp, grid) in zip(axes.flat, panels):
        step_r = max(1, -(-grid.shape[0] // MAX_SIDE))
        step_c = max(1, -(-grid.shape[1] // MAX_SIDE))
        ax.imshow(grid[::step_r, ::step_c], cmap=cmap, vmin=0, vmax=3, aspect="auto", interpolation="nearest")
        ax.set_title(f"{lp.id} ({lp.kind}, {lp.status})", fontsize=9)
        ax.set_xlabel(f"input units ({grid.shape[1]})", fontsize=8)
        ax.set_ylabel(f"output units ({grid.shape[0]})", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.legend(
        handles=[Patch(color=c, label=name) for c, name in zip(COLOURS, LABELS)], loc="lower center", ncol=2, fontsize=8
    )
    verdict = "expected to preserve the old function" if plan.expected_preserved else "not expected to preserve"
    fig.suptitle(f"onnx-surgery plan (--init {plan.init}): {verdict}", fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
