"""Einsum when its equation is a (batched) matrix product: MaxViT's relative attention writes
`B G H I D, B G H J D -> B G H I J` (Q K^T) and `B G H I J, B G H J D -> B G H I D` (weights
times V). Its operands' axes are moved to MatMul's order (batch..., m, k) and (batch..., k, n), the
MatMul rule maps the units, and its output's axes are moved to the equation's. Any other equation
(a trace, a diagonal, more operands, more than one contracted axis) is an op without a rule."""

from __future__ import annotations

from typing import Any, NamedTuple

from .. import heads
from ..errors import SurgeryError
from ..graph import attr
from ..units import TU
from .attention import matmul_activations
from .common import no_rule
from .registry import Walk, rule


class Product(NamedTuple):
    """An Einsum read as a MatMul: each operand's letters in MatMul's order, and the output's."""

    a: str  # operand 0's letters, as given
    b: str
    out: str
    a_mm: str  # batch letters (in output order) + m + k
    b_mm: str  # batch + k + n (an operand without the batch letters of the other is broadcast)
    out_mm: str  # batch + m + n


def terms(equation: str, ranks: list[int | None]) -> tuple[list[str], str] | None:
    """The letters of each operand and of the output, an ellipsis spelled out as digits (equal for
    both operands only); None when the ranks an ellipsis needs are unknown or differ."""
    eq = equation.replace(" ", "")
    lhs, arrow, rhs = eq.partition("->")
    ins = lhs.split(",")
    if "..." in eq:
        spans = {r - (len(t) - 3) for t, r in zip(ins, ranks) if "..." in t and r is not None}
        if len(spans) != 1 or any("..." in t and r is None for t, r in zip(ins, ranks)):
            return None
        dots = "".join(str(i) for i in range(spans.pop()))
        ins = [t.replace("...", dots) for t in ins]
        rhs = rhs.replace("...", dots)
    if not arrow:  # implicit output: the letters seen once, in alphabetical order (ellipsis first)
        seen = "".join(ins)
        rhs = "".join(sorted(c for c in set(seen) if seen.count(c) == 1))
    return ins, rhs


def as_product(equation: str, ranks: list[int | None]) -> Product | None:
    """The equation as a batched matrix product of its two operands, or None when it is not one."""
    parsed = terms(equation, ranks)
    if parsed is None or len(parsed[0]) != 2:
        return None
    (a, b), out = parsed
    if any(len(set(t)) != len(t) for t in (a, b, out)):
        return None
    contracted = (set(a) & set(b)) - set(out)
    if len(contracted) != 1 or set(a) | set(b) != set(out) | contracted:
        return None
    (k,) = contracted
    shared = "".join(c for c in out if c in a and c in b)
    only_a, only_b = ("".join(c for c in out if c in t and c not in u) for t, u in ((a, b), (b, a)))
    if not only_a or not only_b or (len(only_a) > 1 and len(only_b) > 1):
        return None
    # the letters of one operand alone but its last are batch axes the other broadcasts over (bij,jk->bik)
    extra, m, n = only_a[:-1] + only_b[:-1], only_a[-1], only_b[-1]
    a_mm = (extra if extra[:1] in a else "") + shared + m + k
    b_mm = (extra if extra[:1] in b else "") + shared + k + n
    return Product(a, b, out, a_mm, b_mm, extra + shared + m + n)


def reorder(tu: TU | None, frm: str, to: str) -> TU | None:
    """The units of a tensor with axes `frm` once its axes are put in the order `to`."""
    return None if tu is None else heads.move_axes(tu, {i: to.index(c) for i, c in enumerate(frm)}, len(to))


@rule("Einsum", grid=True)
def _einsum(p: Walk, k: int, node: Any, ins: list) -> list:
    equation = attr(node, "equation", b"")
    equation = equation.decode() if isinstance(equation, bytes) else str(equation)
    ranks = [t.rank if t else p.rank(n) for t, n in zip(ins, node.input)]
    prod = as_product(equation, ranks)
    if prod is None or any(r is not None and r != len(t) for r, t in zip(ranks, (prod.a, prod.b))):
        raise no_rule(p, k, node, ins)
    for j, (tu, letters, mm) in enumerate(zip(ins, (prod.a, prod.b), (prod.a_mm, prod.b_mm))):
        if (
            tu is not None
            and node.input[1 - j] in p.gi.weights
            and mm[-1 if j == 0 else -2] in unit_letters(tu, letters)
        ):
            raise SurgeryError(
                f"{p.gi.where}: {p.gi.node_label(k)} (Einsum {equation!r}) contracts units with the weight "
                f"{node.input[1 - j]!r}; onnx-surgery reads the weights of MatMul and Gemm layers only (write the "
                "product as a MatMul, torch.matmul or nn.Linear)"
            )
    mm_ins = [reorder(ins[0], prod.a, prod.a_mm), reorder(ins[1], prod.b, prod.b_mm)]
    (out,) = matmul_activations(p, k, node, mm_ins)
    return [reorder(out, prod.out_mm, prod.out)]


def unit_letters(tu: TU, letters: str) -> set[str]:
    """The letters of the axes that carry units."""
    return {letters[g[0]] for g in heads.grid_of(tu)}
