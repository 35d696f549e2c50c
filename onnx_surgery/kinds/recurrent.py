"""Recurrent layers: LSTM, GRU and RNN, whose weights hold one block of hidden units per gate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx

from ..errors import SurgeryError
from ..graph import GraphIndex, attr
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight


@dataclass(frozen=True)
class RecurrentAttrs(LayerAttrs):
    direction: str = "forward"
    num_directions: int = 1
    linear_before_reset: int = 0


OptionalInputs = dict[int, tuple[str, tuple[str, ...], int]]  # input -> (slot, roles, blocks of hidden units)
_LSTM_ONLY: OptionalInputs = {6: ("initial_c", ("dir", "none", "out"), 1), 7: ("peephole", ("dir", "out"), 3)}


class Recurrent(LayerKind):
    recurrent = True

    def __init__(self, op: str, gates: int, extra: OptionalInputs | None = None, reset_order: bool = False):
        self.name, self.ops, self.gates = op.lower(), (op,), gates
        # its optional inputs beyond W and R; the bias holds W's and R's gates
        self.optional: OptionalInputs = {
            3: ("bias", ("dir", "out"), 2 * gates),
            5: ("initial_h", ("dir", "none", "out"), 1),
            **(extra or {}),
        }
        self.reset_order = reset_order  # linear_before_reset changes what the weights mean (GRU)
        self.slots = {"weight": ("dir", "out", "in"), "recurrence": ("dir", "out", "self")}
        self.slots.update({name: roles for name, roles, _ in self.optional.values()})

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        if len(node.input) < 3 or not (is_weight(gi, node.input[1]) and is_weight(gi, node.input[2])):
            return None
        gates = self.gates
        w_shape = init_shape(gi, node.input[1])
        r_shape = init_shape(gi, node.input[2])
        where = f"{gi.where}: {gi.node_label(k)}"
        if (
            len(w_shape) != 3
            or len(r_shape) != 3
            or w_shape[1] % gates
            or r_shape[:2] != w_shape[:2]
            or r_shape[2] * gates != w_shape[1]
        ):
            raise SurgeryError(
                f"{where}: weights of shapes {w_shape} and {r_shape} do not make "
                f"a {node.op_type} (W [directions, {gates}*hidden, inputs], R [directions, {gates}*hidden, hidden])"
            )
        hidden = attr(node, "hidden_size", w_shape[1] // gates)
        if hidden != w_shape[1] // gates:
            raise SurgeryError(
                f"{where}: hidden_size {hidden!r} does not match its weights ({w_shape[1] // gates} units)"
            )
        if attr(node, "layout", 0) != 0:
            raise SurgeryError(f"{where} uses layout=1 (batch-first); only layout 0 is supported")
        slots = {
            "weight": Slot("weight", node.input[1], ("dir", "out", "in"), gates, tuple(w_shape)),
            "recurrence": Slot("recurrence", node.input[2], ("dir", "out", "self"), gates, tuple(r_shape)),
        }
        for idx, (name, roles, g) in self.optional.items():
            if len(node.input) > idx and is_weight(gi, node.input[idx]):
                shape = init_shape(gi, node.input[idx])
                if len(shape) != len(roles) or shape[0] != w_shape[0] or shape[-1] != g * hidden:
                    raise SurgeryError(
                        f"{where}: its {name} {node.input[idx]!r} has shape "
                        f"{shape}; {node.op_type} needs [{w_shape[0]}, {'batch, ' if len(roles) == 3 else ''}"
                        f"{g * hidden}]"
                    )
                slots[name] = Slot(name, node.input[idx], roles, g, tuple(shape))
            elif name == "bias":
                slots[name] = Slot(name, "", roles, g)
        outs = []
        if len(node.output) > 0 and node.output[0]:
            outs.append((node.output[0], 3))
        for o in node.output[1:3]:
            if o:
                outs.append((o, 2))
        direction = attr(node, "direction", b"forward")
        direction = direction.decode() if isinstance(direction, bytes) else direction
        attrs = RecurrentAttrs(w_shape[2], hidden, direction, w_shape[0], attr(node, "linear_before_reset", 0))
        return Layer("", self.name, k, [k], node.input[0], 2, outs, slots, attrs=attrs)

    def why_not_identity(self, layer: Layer) -> str:
        return "a recurrent layer cannot be an identity"

    def incompatible(self, new: Layer, old: Layer) -> str | None:
        a, b = _attrs(new), _attrs(old)
        if a.direction != b.direction:
            return f"direction changed ({b.direction} -> {a.direction})"
        if self.reset_order and a.linear_before_reset != b.linear_before_reset:
            return "linear_before_reset changed"
        return None

    def slot_input(self, layer: Layer, slot: str) -> int | None:
        return next(idx for idx, (name, _, _) in self.optional.items() if name == slot)

    def created_values(self, layer: Layer, values: np.ndarray) -> np.ndarray:
        return values.reshape(1, -1).repeat(_attrs(layer).num_directions, axis=0)


def _attrs(layer: Layer) -> RecurrentAttrs:
    assert isinstance(layer.attrs, RecurrentAttrs)
    return layer.attrs


LSTM = Recurrent("LSTM", 4, _LSTM_ONLY)
GRU = Recurrent("GRU", 3, reset_order=True)
RNN = Recurrent("RNN", 1)
