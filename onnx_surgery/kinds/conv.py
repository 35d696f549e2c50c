"""Convolutions: Conv (plain, depthwise, grouped) and ConvTranspose."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx

from ..errors import SurgeryError
from ..graph import GraphIndex, attr
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight
from .dense import eye_or_zero, sizes_or_layout


@dataclass(frozen=True)
class ConvAttrs(LayerAttrs):
    group: int = 1
    grouped: bool = False  # groups that are neither 1 nor depthwise: remapped group by group (regroup)
    kernel: tuple[int, ...] = ()
    pads: tuple[int, ...] | None = None
    strides: tuple[int, ...] | None = None
    dilations: tuple[int, ...] | None = None
    auto_pad: str = "NOTSET"


def _ints(value) -> tuple[int, ...] | None:
    return None if value is None else tuple(int(v) for v in value)


class Conv(LayerKind):
    slots = {"weight": ("in", "out", "k", "none"), "bias": ("out", "none")}

    def __init__(self, transpose: bool):
        self.transpose = transpose
        self.name = "convtranspose" if transpose else "conv"
        self.ops = ("ConvTranspose",) if transpose else ("Conv",)
        self.zero_in_residual = not transpose

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        if len(node.input) < 2 or not is_weight(gi, node.input[1]):
            return None
        w = node.input[1]
        shape = init_shape(gi, w)
        if len(shape) < 3:
            return None
        group = attr(node, "group", 1)  # at least 1 (attributes.py)
        spatial = tuple(f"k{i}" for i in range(len(shape) - 2))
        if self.transpose:
            in_size, out_size = shape[0], shape[1] * group
        else:
            out_size, in_size = shape[0], shape[1] * group
        tied = False
        roles: tuple[str, ...] | None
        if group == 1:
            roles = ("in", "out") + spatial if self.transpose else ("out", "in") + spatial
        elif not self.transpose and group == in_size and out_size == in_size:
            roles = ("out", "none") + spatial  # depthwise: filter c reads channel c only
            tied = True
        elif not self.transpose:
            roles = ("out", "in") + spatial  # grouped: 'in' is the inputs of one group (planner: regroup)
        else:
            roles = None  # grouped ConvTranspose: see plan
        bias = node.input[2] if len(node.input) > 2 and is_weight(gi, node.input[2]) else ""
        if bias and init_shape(gi, bias) != [out_size]:
            raise SurgeryError(
                f"{gi.where}: {gi.node_label(k)}: its bias {bias!r} has shape {init_shape(gi, bias)}; "
                f"{node.op_type} takes a 1-D bias of its {out_size} output channels"
            )
        slots = {
            "weight": Slot("weight", w, roles or tuple("none" for _ in shape), shape=tuple(shape)),
            "bias": Slot(
                "bias",
                bias,
                ("out",) if tied or roles else ("none",),
                shape=tuple(init_shape(gi, bias)) if bias else (),
            ),
        }
        auto_pad = attr(node, "auto_pad", b"NOTSET")
        attrs = ConvAttrs(
            in_size,
            out_size,
            group,
            group > 1 and not tied,
            tuple(shape[2:]),
            _ints(attr(node, "pads")),
            _ints(attr(node, "strides")),
            _ints(attr(node, "dilations")),
            auto_pad.decode() if isinstance(auto_pad, bytes) else auto_pad,
        )
        return Layer("", self.name, k, [k], node.input[0], 1, [(node.output[0], 1)], slots, tied=tied, attrs=attrs)

    def identity_possible(self, layer: Layer) -> bool:
        a = _attrs(layer)
        if self.transpose or a.group != 1 or a.in_size != a.out_size or any(k % 2 == 0 for k in a.kernel):
            return False
        if any(s != 1 for s in (a.strides or [])) or any(d != 1 for d in (a.dilations or [])):
            return False
        if a.auto_pad in ("SAME_UPPER", "SAME_LOWER"):
            return True
        pads = a.pads or [0] * (2 * len(a.kernel))
        half = [k // 2 for k in a.kernel]
        return list(pads) == half + half

    def why_not_identity(self, layer: Layer) -> str:
        return super().why_not_identity(layer) if self.transpose else sizes_or_layout(layer)

    def identity_init(self, layer: Layer, slot: str, roles: tuple[str, ...], out: np.ndarray) -> None:
        eye_or_zero(layer, slot, roles, out, tuple(k // 2 for k in _attrs(layer).kernel))

    def pairable(self, old: Layer, new: Layer) -> bool:
        return len(_attrs(old).kernel) == len(_attrs(new).kernel)

    def incompatible(self, new: Layer, old: Layer) -> str | None:
        a, b = _attrs(new), _attrs(old)
        if len(a.kernel) != len(b.kernel):
            return f"kernel rank changed ({len(b.kernel)}-D -> {len(a.kernel)}-D)"
        if self.transpose and (a.grouped or b.grouped):
            return f"grouped convolution (group {b.group} -> {a.group}) is not remapped"
        if new.tied != old.tied:
            return f"group structure changed (group {b.group} -> {a.group})"
        return None

    def shape_change(self, new: Layer, old: Layer) -> tuple[str, str] | None:
        a, b = _attrs(new), _attrs(old)
        if a.kernel == b.kernel:
            return None
        return f"kernel {list(b.kernel)} -> {list(a.kernel)}: the centred overlap is copied", "changed its kernel size"

    def regroup(self, new: Layer, old: Layer, in_map: np.ndarray, out_map: np.ndarray) -> np.ndarray | str | None:
        """Output channel o of a grouped conv reads the inputs of its group through weight[o, :]: a copy is
        exact when every copied channel's group reads its old group's inputs at the same positions (groups
        added whole, or each group widened alike). Positions reading a new input or one of another group
        get no partner (preserve zeroes them)."""
        a, b = _attrs(new), _attrs(old)
        if not (a.grouped or b.grouped) or self.transpose:
            return None
        why = f"grouped convolution (group {b.group} -> {a.group})"
        new_w, old_w = new.in_size // a.group, old.in_size // b.group  # inputs per group
        rows = np.flatnonzero(out_map >= 0)
        if not len(rows):
            return np.full(new_w, -1, dtype=np.int64)
        new_g = rows // (new.out_size // a.group)
        old_g = out_map[rows] // (old.out_size // b.group)
        cols = in_map[new_g[:, None] * new_w + np.arange(new_w)]
        within = np.where((cols >= 0) & (cols // old_w == old_g[:, None]), cols - old_g[:, None] * old_w, -1)
        if not (within == within[0]).all():
            return f"{why}: the new groups do not hold each old group's inputs at the same places; not remapped"
        if sorted(within[0][within[0] >= 0].tolist()) != list(range(old_w)):
            return f"{why}: a group no longer reads all of its old inputs; not remapped"
        return within[0]

    def slot_input(self, layer: Layer, slot: str) -> int | None:
        return 2


def _attrs(layer: Layer) -> ConvAttrs:
    assert isinstance(layer.attrs, ConvAttrs)
    return layer.attrs
