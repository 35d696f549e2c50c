"""Unit ids as a union-find: ops that add or multiply two streams position by
position (a residual `x + f(x)`) make their units one and the same."""

from __future__ import annotations

from dataclasses import dataclass

from .errors import SurgeryError


@dataclass
class TU:
    """The units a tensor carries: one id per position along `axis` of a tensor of rank `rank`."""

    axis: int
    ids: list[str]
    rank: int
    # units spread over several axes (attention heads): ((axis, n, inner), ...) outer first; `ids` are
    # the cells in C order over these; `inner` is the size of the axis's static factor inside the
    # units (a head axis merged into `batch*heads` has one outside); None: units fill `axis` alone
    grid: tuple | None = None


class UnitTable:
    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self.order: dict[str, int] = {}
        self.fixed: set[str] = set()

    def add(self, uid: str, fixed: bool = False) -> str:
        if uid not in self.parent:
            self.parent[uid] = uid
            self.order[uid] = len(self.order)
        if fixed:
            self.fixed.add(uid)
        return uid

    def find(self, uid: str) -> str:
        parent = self.parent
        root = parent.get(uid)
        if root is None or root == uid:  # unknown, or a representative: most calls
            return uid
        while parent[root] != root:
            root = parent[root]
        while parent[uid] != root:
            parent[uid], uid = root, parent[uid]
        return root

    def is_fixed(self, uid: str) -> bool:
        return self.find(uid) in self.fixed

    def union(self, a: str, b: str) -> bool:
        """Join two classes; False when both are fixed (declared) ids that differ."""
        self.add(a)
        self.add(b)
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        fa, fb = ra in self.fixed, rb in self.fixed
        if fa and fb:
            return False
        # the representative: a declared id wins, then the id seen first
        if fb or (not fa and self.order[rb] < self.order[ra]):
            ra, rb = rb, ra
        self.parent[rb] = ra
        return True

    def unify(self, a: list[str], b: list[str], where: str) -> None:
        if len(a) != len(b):
            raise SurgeryError(
                f"{where}: operands carry {len(a)} and {len(b)} units; a residual stream must have the same width "
                "in every block that writes to it"
            )
        bad = [(x, y) for x, y in zip(a, b) if not self.union(x, y)]
        if bad:
            raise SurgeryError(
                f"{where}: operands carry different declared unit ids ({_short(a)} vs {_short(b)}); "
                "position k of both must be the same unit"
            )

    def rename(self, uid: str, new: str) -> bool:
        """Make `new` the name of uid's class (a unit renamed by where it sits in a head split);
        False when the class is declared or `new` already names another class."""
        root = self.find(uid)
        if root == new:
            return True
        if root in self.fixed or new in self.parent:
            return False
        self.add(new)
        self.parent[root] = new
        return True

    def resolve(self, ids: list[str]) -> list[str]:
        find = self.find
        return [find(u) for u in ids]


def _short(ids: list[str], n: int = 6) -> str:
    head = ", ".join(ids[:n])
    return f"[{head}{', ...' if len(ids) > n else ''}]"
