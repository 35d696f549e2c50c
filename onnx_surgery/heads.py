"""Units spread over several axes: a projection split into (heads, head_dim), heads merged into
the batch axis (`batch*heads`) and merged back. A grid is ((axis, n, inner, whole), ...) in the
tensor's C order (outer first); a TU's `ids` list its cells in that order. `inner` is the static
size inside the units on that axis (1 unless other dims were merged below them), `whole` says the
axis holds nothing else (no batch merged outside them)."""

from __future__ import annotations

import math
import re

import numpy as np

from .errors import SurgeryError
from .units import TU

_TAIL = re.compile(r"^(.*:)((?:\d+\.)*)(\d+)$")


def grid_of(tu: TU) -> list[tuple]:
    return list(tu.grid) if tu.grid else [(tu.axis, len(tu.ids), 1, True)]


def sizes(grid) -> list[int]:
    return [g[1] for g in grid]


def make_tu(grid, ids: list[str], rank: int) -> TU:
    """Canonical form: digits in tensor order (ids permuted along), adjacent digits merged; a
    single digit that fills its axis is a plain TU."""
    grid = list(grid)
    order = sorted(range(len(grid)), key=lambda i: (grid[i][0], -grid[i][2]))
    if order != list(range(len(grid))):
        cells = np.arange(len(ids)).reshape(sizes(grid)).transpose(order).ravel()
        ids = [ids[i] for i in cells]
        grid = [grid[i] for i in order]
    merged: list[tuple] = []
    for g in grid:
        if merged and merged[-1][0] == g[0] and merged[-1][2] == g[1] * g[2]:
            a, n, _, whole = merged[-1]
            merged[-1] = (a, n * g[1], g[2], whole)
        else:
            merged.append(g)
    merged = [g for g in merged if g[1] > 1 or len(merged) == 1]
    if len(merged) == 1 and merged[0][2] == 1 and merged[0][3]:
        return TU(merged[0][0], ids, rank)
    return TU(merged[-1][0], ids, rank, tuple(merged))


def _strides(shape) -> list[int]:
    """C-order strides, in elements."""
    return [math.prod(shape[i + 1 :]) for i in range(len(shape))]


def reshape_grid(tu: TU, in_shape: list[int], out_shape: list[int]):
    """Where each digit of the units lands through a reshape of concrete shapes: (grid, pieces),
    `pieces[g]` the sizes digit g was cut into. Raises SurgeryError when a digit would be cut
    where its size does not divide."""
    grid = grid_of(tu)
    st_in, st_out = _strides(in_shape), _strides(out_shape)
    new, pieces = [], []
    for axis, n, inner, whole in grid:
        size = in_shape[axis]
        if size % (n * inner) or (whole and size != n * inner):
            raise SurgeryError(f"axis {axis} of shape {list(in_shape)} cannot hold {n} units")
        lo_all, hi_all = st_in[axis] * inner, st_in[axis] * inner * n
        cut = []
        for b in range(len(out_shape)):
            lo, hi = max(lo_all, st_out[b]), min(hi_all, st_out[b] * out_shape[b])
            if hi <= lo:
                continue
            if lo % st_out[b] or hi % lo or (st_out[b] * out_shape[b]) % hi or lo % lo_all:
                raise SurgeryError(
                    f"reshape from {list(in_shape)} to {list(out_shape)} cuts {n} units where their "
                    "count does not divide"
                )
            k_in, k = lo // st_out[b], hi // lo
            new.append((b, k, k_in, k * k_in == out_shape[b]))
            cut.append(k)
        if int(np.prod(cut)) != n:
            if n == 1:
                cut = [1]
            else:
                raise SurgeryError(f"reshape from {list(in_shape)} to {list(out_shape)} loses some of {n} units")
        pieces.append(cut)
    return new, pieces


def split_names(ids: list[str], grid, g: int, cut: list[int]) -> dict[str, str] | None:
    """New names for the cells when digit g is cut into `cut`: a unit named `<layer>:...<p>`, p its
    position along the digit, becomes `<layer>:...<p1>.<p2>` (so that a head and a position inside it
    are both ids: head 2 of a model with 3 heads is head 2 of one with 2). None when the names do not
    count positions along that digit (declared ids, a stream of several layers)."""
    if len(cut) < 2:
        return None
    pos = np.unravel_index(np.arange(len(ids)), sizes(grid))[g]
    total = int(np.prod(cut))
    # every position's new digits at once (one numpy call per unit was most of the planning of a wide model)
    digits = zip(*(d.tolist() for d in np.unravel_index(np.minimum(pos, total - 1), cut)))
    out = {}
    for uid, p, d in zip(ids, pos.tolist(), digits):
        m = _TAIL.match(uid)
        if m is None or int(m.group(3)) != p:
            return None
        if p >= total:
            np.unravel_index(p, cut)  # raises, as for any position the cut does not hold
        out[uid] = m.group(1) + m.group(2) + ".".join(map(str, d))
    return out


def base(uid: str) -> str:
    """The layer part of a unit's name (`in_proj:1.0.3` -> `in_proj`)."""
    return uid.rsplit(":", 1)[0]


def pick(tu: TU, axis: int, idx: list[int], keep_axis: bool, where: str) -> TU | None:
    """The cells at positions `idx` along tensor axis `axis` (Gather/Slice on a grid)."""
    grid = grid_of(tu)
    on = [i for i, g in enumerate(grid) if g[0] == axis]
    if not on:
        return tu
    if len(on) > 1 or grid[on[0]][2] != 1 or not grid[on[0]][3]:
        raise SurgeryError(f"{where}: picks positions of an axis that holds heads merged with other dimensions")
    g = on[0]
    cells = np.arange(len(tu.ids)).reshape(sizes(grid))
    cells = np.take(cells, idx, axis=g)
    ids = [tu.ids[i] for i in cells.ravel()]
    if keep_axis:
        grid[g] = (axis, len(idx), 1, True)
        return make_tu(grid, ids, tu.rank)
    del grid[g]
    grid = [(a - 1 if a > axis else a, n, inn, w) for a, n, inn, w in grid]
    if not grid:
        return None
    return make_tu(grid, ids, tu.rank - 1)


def move_axes(tu: TU, mapping, rank: int) -> TU:
    """The same cells with tensor axis a renumbered mapping[a]."""
    grid = [(mapping[a], n, inn, w) for a, n, inn, w in grid_of(tu)]
    return make_tu(grid, tu.ids, rank)
