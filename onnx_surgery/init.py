"""Small pure initialisers, named by what they do (like torch.nn.init)."""

from __future__ import annotations

import numpy as np


def along(axis: int, positions) -> tuple:
    """The index of `positions` (a list, an array or a slice) along `axis` (every position of the axes before it)."""
    return (slice(None),) * axis + (positions,)


def zeros_(a: np.ndarray, axis: int, positions: np.ndarray) -> None:
    """Zero the slices of `a` at `positions` along `axis`."""
    if len(positions):
        a[along(axis, positions)] = 0


def eye_(
    a: np.ndarray, out_axis: int, in_axis: int, pairs: list[tuple[int, int]], centre: tuple[int, ...] = ()
) -> None:
    """Zero `a`, then put a one at (out j, in i[, the centre tap]) for each pair: a dense eye
    or a conv dirac. The centre, not a corner, so that a same-padded kernel is an exact identity."""
    a[...] = 0
    if not pairs:
        return
    outs = np.array([p[0] for p in pairs])
    ins = np.array([p[1] for p in pairs])
    index: list = [None] * a.ndim
    index[out_axis] = outs
    index[in_axis] = ins
    k = 0
    for axis in range(a.ndim):
        if index[axis] is None:
            index[axis] = np.full(len(pairs), centre[k] if k < len(centre) else 0)
            k += 1
    a[tuple(index)] = 1
