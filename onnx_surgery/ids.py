"""Reading the annotation contract: unit ids, unit axes, renames and default layer ids.

The keys and what they mean are in ``contract.py``; this module reads and checks them and
derives the defaults where a model has none.
"""

from __future__ import annotations

import json

from .contract import AXIS_PREFIX, LAYER_ID, RENAME_PREFIX, UNITS_PREFIX
from .errors import SurgeryError


def props(proto) -> dict[str, str]:
    return {p.key: p.value for p in proto.metadata_props}


def set_prop(proto, key: str, value: str) -> None:
    for p in proto.metadata_props:
        if p.key == key:
            p.value = value
            return
    entry = proto.metadata_props.add()
    entry.key, entry.value = key, value


def parse_id_list(text: str, where: str) -> list[str]:
    """A JSON list of distinct strings (numbers are accepted and turned into strings)."""
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise SurgeryError(
            f'{where}: unit ids are not valid JSON ({getattr(exc, "msg", exc)}); write a JSON list such as ["x", "y"]'
        ) from None
    except RecursionError:
        raise SurgeryError(
            f'{where}: unit ids are nested too deeply; write a flat JSON list such as ["x", "y"]'
        ) from None
    if not isinstance(value, list) or not all(isinstance(v, (str, int)) and not isinstance(v, bool) for v in value):
        raise SurgeryError(f"{where}: unit ids must be a JSON list of strings")
    ids = [str(v) for v in value]
    check_distinct(ids, where)
    return ids


def check_distinct(ids: list[str], where: str) -> None:
    seen: set[str] = set()
    for u in ids:
        if u in seen:
            raise SurgeryError(f"{where}: unit id {u!r} is listed twice; every unit needs its own id")
        seen.add(u)


def declared_units(meta: dict[str, str], tensor: str, where: str) -> list[str] | None:
    text = meta.get(UNITS_PREFIX + tensor)
    return None if text is None else parse_id_list(text, f"{where}: units of {tensor!r}")


def declared_axis(meta: dict[str, str], tensor: str, where: str) -> int | None:
    text = meta.get(AXIS_PREFIX + tensor)
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        raise SurgeryError(f"{where}: {AXIS_PREFIX}{tensor} must be an integer axis, got {text!r}") from None


def renames(meta: dict[str, str]) -> dict[str, str]:
    """new name -> old name, from the model's metadata."""
    return {k[len(RENAME_PREFIX) :]: v for k, v in meta.items() if k.startswith(RENAME_PREFIX)}


MAX_UNITS = 1 << 24  # units on one axis: more is a hostile or broken shape, not a network


def check_count(n: int, where: str) -> None:
    if n > MAX_UNITS:
        raise SurgeryError(f"{where}: {n} units on one axis are more than onnx-surgery handles ({MAX_UNITS})")


def positional(n: int, where: str = "model") -> list[str]:
    check_count(n, where)
    return [str(i) for i in range(n)]


def scope_from_name(name: str) -> str | None:
    """'/fc1/Gemm' -> 'fc1'; '/head/head.0/MatMul' -> 'head.0'; 'sequential/dense_1/MatMul' -> 'dense_1'."""
    parts = [p for p in name.split("/") if p]
    return parts[-2] if len(parts) >= 2 else None


def default_layer_id(
    node,
    weight_name: str | None,
    exporter_scope: str | None = None,
    weight_module: str | None = None,
    exporter_name: str | None = None,
) -> str:
    """The layer id where no annotation says otherwise (docs/concepts.md, 'The annotation contract'), from what the
    normalisation passes found, in this order: `exporter_scope` (the module an exporter recorded for
    the node), `weight_module` (the module its weight's name gives), the scope in the node's name, then
    `exporter_name` (the id an exporter's name of a fused node implies)."""
    meta = props(node)
    if LAYER_ID in meta:
        return meta[LAYER_ID]
    scope = scope_from_name(node.name)
    return exporter_scope or weight_module or scope or exporter_name or node.name or weight_name or node.op_type
