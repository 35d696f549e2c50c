"""Layer ids by role, not by position in an ``nn.Sequential`` (the SB3 and RLlib converters).

The torch export names a layer by its module path (``q_net.0``, ``pi.net.mlp.2``): a hidden layer
inserted before the output layer would shift the output layer's index and pair it with the new
hidden layer.  Renamed by role, the k-th Linear of a stack is ``<stack>.hidden<k>``, the last
Linear of a stack that ends in its output layer ``<stack>.out``, the k-th Conv2d
``<stack>.conv<k>``; so ``[8]`` -> ``[8, 8]`` keeps ``<stack>.out`` the output layer.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping

import onnx
from torch import nn

from onnx_surgery import contract

from . import _common as C


def role_names(module: nn.Module, ends_in_output: Callable[[str], bool]) -> dict[str, str]:
    """Module name -> role name for every Linear / Conv2d inside an nn.Sequential.

    Args:
        module: a torch module.
        ends_in_output: says of an ``nn.Sequential``'s module name whether its last Linear is the
            network's output layer (``<stack>.out``) rather than a hidden one.

    Returns:
        The module name of each such layer -> its role name.

    Examples:
        >>> net = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
        >>> role_names(net, lambda name: True)
        {'0': 'hidden0', '2': 'out'}
    """
    roles: dict[str, str] = {}
    for name, mod in module.named_modules():
        if not isinstance(mod, nn.Sequential):
            continue
        prefix = f"{name}." if name else ""
        children = list(mod.named_children())
        linears = [n for n, c in children if isinstance(c, nn.Linear)]
        output = ends_in_output(name)
        convs = 0
        for n, child in children:
            if isinstance(child, nn.Linear):
                k = linears.index(n)
                last = output and k == len(linears) - 1
                roles[prefix + n] = prefix + ("out" if last else f"hidden{k}")
            elif isinstance(child, nn.Conv2d):
                roles[prefix + n] = f"{prefix}conv{convs}"
                convs += 1
    return roles


def role(layer: str, roles: Mapping[str, str]) -> str:
    """The role id of a layer id: by the longest module name that is the id or its prefix.

    Args:
        layer: a layer id as the torch export writes it (``q_net.4``, ``lstm.l0``).
        roles: module name -> role name (``role_names``).

    Returns:
        The layer id with its module name replaced by the role name (unchanged when none is).

    Examples:
        >>> role("pi.net.mlp.0", {"pi.net.mlp.0": "pi.net.mlp.out"})
        'pi.net.mlp.out'
    """
    best = max((m for m in roles if layer == m or layer.startswith(m + ".")), key=len, default=None)
    return layer if best is None else roles[best] + layer[len(best) :]


def relabel(model: onnx.ModelProto, roles: Mapping[str, str]) -> None:
    """Rename the layer ids of an exported model's nodes and parameter map by ``roles``, in place.

    Args:
        model: a model exported by ``converters.torch.export`` (it has a parameter map).
        roles: module name -> role name (``role_names``).

    Examples:
        >>> relabel(model, role_names(net, lambda name: True))
    """
    for node in model.graph.node:
        lid = C.get_meta(node.metadata_props, contract.LAYER_ID)
        if lid is not None:
            C.set_meta(node.metadata_props, contract.LAYER_ID, role(lid, roles))
    raw = C.get_meta(model.metadata_props, contract.PARAM_MAP_KEY)
    assert raw is not None, "export wrote the param map"
    doc = json.loads(raw)
    for entry in doc["params"]:
        entry["layer"] = role(entry["layer"], roles)
    C.set_meta(model.metadata_props, contract.PARAM_MAP_KEY, json.dumps(doc))
