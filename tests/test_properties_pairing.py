"""Property tests for pairing (issue 12): a random dense or conv stack (or two parallel branches),
layers inserted, removed, widened and renamed at random, no id annotation anywhere; `auto` pairing must either preserve the
old function (checked by our own onnxruntime comparison) or refuse, never return a
non-preserving result for a preservable edit. scripts/pairing_property_run.py counts a larger run."""
from __future__ import annotations

import random
import warnings
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper


import onnx_surgery as S  # noqa: E402
from helpers import run, torch_export  # noqa: E402

warnings.filterwarnings("ignore")
TOL = 1e-4
NAMINGS = ("keep", "sequential", "keras", "fresh", "shuffle")


@dataclass
class Case:
    kind: str                       # dense | conv
    old: list[int]                  # widths: input, hidden..., output
    new: list[int]
    old_names: list[str]
    new_names: list[str]
    edits: list[str] = field(default_factory=list)
    preservable: bool = True
    chains: tuple = ()              # branch: the widths of each branch, old then new


def make_branch_case(pick) -> Case:
    """Two parallel dense branches read the input and are concatenated into a head: a branch may
    be widened or grow a layer, names are kept, fresh or swapped between the branches."""
    n_in, out = pick([3, 4]), pick([2, 3])
    old = [[n_in, pick([4, 6, 8])], [n_in, pick([4, 6, 8])]]
    new = [list(c) for c in old]
    origin = [[0], [0]]
    edits = []
    for _ in range(pick([1, 2])):
        what, b = pick(["widen", "insert", "rename"]), pick([0, 1])
        if what == "widen":
            new[b][-1] += pick([1, 2, 4])
        elif what == "insert":      # behind the branch's ReLU, followed by one
            new[b].append(new[b][-1])
            origin[b].append(None)
        edits.append(f"{what} {'ab'[b]}" if what != "rename" else "rename")
    naming = pick(["keep", "fresh", "swap"])
    old_names = ["a0", "b0", "head"]
    tag = {"keep": ("a", "b"), "fresh": ("x", "y"), "swap": ("b", "a")}[naming]
    new_names = [f"{tag[b]}{p}" if o is not None else f"{'ab'[b]}_new{p}" for b in (0, 1)
                 for p, o in enumerate(origin[b])] + ["head" if naming != "fresh" else "out"]
    edits.append(f"names {naming}")
    square = all(new[b][p] == new[b][p + 1] for b in (0, 1) for p, o in enumerate(origin[b]) if o is None)
    return Case("branch", [n_in, out], [n_in, out], old_names, new_names, edits, square, (old, new))


def build_branches(n_in: int, chains: list[list[int]], out: int, names: list[str], seed: int):
    """obs -> two ReLU dense chains -> Concat -> head -> q, with onnx.helper."""
    rng = np.random.default_rng(seed)
    nodes, inits, ends, k = [], [], [], 0
    for chain in chains:
        x = "obs"
        for a, b in zip(chain, chain[1:]):
            nm = names[k]
            k += 1
            inits += [numpy_helper.from_array((rng.standard_normal((b, a)) / np.sqrt(a)).astype(np.float32), f"{nm}.weight"),
                      numpy_helper.from_array((rng.standard_normal(b) * 0.3).astype(np.float32), f"{nm}.bias")]
            nodes += [helper.make_node("Gemm", [x, f"{nm}.weight", f"{nm}.bias"], [f"{nm}.y"], name=f"/{nm}/Gemm", transB=1),
                      helper.make_node("Relu", [f"{nm}.y"], [f"{nm}.r"], name=f"/{nm}/Relu")]
            x = f"{nm}.r"
        ends.append(x)
    nodes.append(helper.make_node("Concat", ends, ["cat"], name="cat", axis=1))
    width = sum(c[-1] for c in chains)
    nm = names[k]
    inits += [numpy_helper.from_array((rng.standard_normal((out, width)) / np.sqrt(width)).astype(np.float32), f"{nm}.weight"),
              numpy_helper.from_array((rng.standard_normal(out) * 0.3).astype(np.float32), f"{nm}.bias")]
    nodes.append(helper.make_node("Gemm", ["cat", f"{nm}.weight", f"{nm}.bias"], ["q"], name=f"/{nm}/Gemm", transB=1))
    graph = helper.make_graph(nodes, "branches", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", n_in])],
                              [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", out])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def make_case(pick) -> Case:
    """A random stack and a random edit; pick(options) chooses one of a list."""
    kind = pick(["dense", "conv", "branch"])
    if kind == "branch":
        return make_branch_case(pick)
    depth = pick([2, 3, 4])
    widths = [pick([3, 4])] + [pick([4, 6, 8]) for _ in range(depth - 1)] + [pick([2, 3])]
    new = list(widths)
    origin = list(range(depth))          # for each new layer, the old layer it continues (None: inserted)
    edits = []
    for _ in range(pick([1, 2])):
        what = pick(["insert", "insert", "widen", "remove", "rename"])
        hidden = len(new) - 2
        if what == "widen" and hidden >= 1:
            i = pick(list(range(1, hidden + 1)))
            new[i] += pick([1, 2, 4])
            edits.append(f"widen {i}")
        elif what == "insert" and hidden >= 1:
            p = pick(list(range(1, len(new) - 1)))   # after layer p-1 (behind a ReLU), before layer p
            new.insert(p, new[p])
            origin.insert(p, None)
            edits.append(f"insert {p}")
        elif what == "remove":
            sq = [p for p in range(1, len(new) - 2) if new[p] == new[p + 1]]  # a square hidden layer
            if sq:
                p = pick(sq)
                del new[p + 1]
                del origin[p]
                edits.append(f"remove {p}")
        else:
            edits.append("rename")
    naming = pick(list(NAMINGS))
    if naming == "sequential":      # an nn.Sequential: Linear, ReLU, Linear, ... numbered by position
        old_names = [str(2 * i) for i in range(depth)]
        new_names = [str(2 * i) for i in range(len(origin))]
    elif naming == "keras":
        old_names = ["dense" if i == 0 else f"dense_{i}" for i in range(depth)]
        new_names = ["dense" if i == 0 else f"dense_{i}" for i in range(len(origin))]
    else:
        old_names = [f"l{i}" for i in range(depth)]
        if naming == "keep":
            new_names = [old_names[o] if o is not None else f"new{i}" for i, o in enumerate(origin)]
        elif naming == "fresh":
            new_names = [f"m{i}" for i in range(len(origin))]
        else:   # names shuffled among the layers: they contradict the graph
            perm = list(range(depth))
            random.Random(pick(list(range(1000)))).shuffle(perm)
            new_names = [old_names[perm[o]] if o is not None else f"new{i}" for i, o in enumerate(origin)]
    edits.append(f"names {naming}")
    # preservable: nothing removed, and every inserted layer still square (a later widening of its
    # input makes it one that cannot start as an identity)
    square = all(new[p] == new[p + 1] for p, o in enumerate(origin) if o is None)
    return Case(kind, widths, new, old_names, new_names, edits,
                square and not any(e.startswith("remove") for e in edits))


def build(kind: str, widths: list[int], names: list[str], seed: int):
    """A ReLU stack built with onnx.helper; default layer ids come from the weight names."""
    rng = np.random.default_rng(seed)
    nodes, inits = [], []
    x = "obs"
    n = len(widths) - 1
    for i, (a, b) in enumerate(zip(widths, widths[1:])):
        nm = names[i]
        conv = kind == "conv" and i < n - 1
        shape = (b, a, 3, 3) if conv else (b, a)
        w = (rng.standard_normal(shape) / np.sqrt(a * (9 if conv else 1))).astype(np.float32)
        inits += [numpy_helper.from_array(w, f"{nm}.weight"),
                  numpy_helper.from_array((rng.standard_normal(b) * 0.3).astype(np.float32), f"{nm}.bias")]
        y = f"{nm}.y"
        if conv:
            nodes.append(helper.make_node("Conv", [x, f"{nm}.weight", f"{nm}.bias"], [y], name=f"/{nm}/Conv",
                                          kernel_shape=[3, 3], pads=[1, 1, 1, 1]))
        else:
            if kind == "conv" and i == n - 1:
                nodes.append(helper.make_node("GlobalAveragePool", [x], ["gap"], name="gap"))
                nodes.append(helper.make_node("Flatten", ["gap"], ["flat"], name="flat"))
                x = "flat"
            nodes.append(helper.make_node("Gemm", [x, f"{nm}.weight", f"{nm}.bias"], [y], name=f"/{nm}/Gemm", transB=1))
        x = y
        if i < n - 1:
            nodes.append(helper.make_node("Relu", [y], [y + ".r"], name=f"/relu{i}/Relu"))
            x = y + ".r"
    nodes.append(helper.make_node("Identity", [x], ["q"], name="out"))
    in_shape = ["N", widths[0], 5, 5] if kind == "conv" else ["N", widths[0]]
    graph = helper.make_graph(nodes, "stack", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, in_shape)],
                              [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", widths[-1]])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def own_diff(old, new, kind: str, n_in: int) -> float:
    """Our own comparison: the same random inputs into both models, max abs difference of q."""
    rng = np.random.default_rng(7)
    x = rng.standard_normal((16, n_in, 5, 5) if kind == "conv" else (16, n_in)).astype(np.float32)
    return float(np.abs(run(old, {"obs": x})["q"] - run(new, {"obs": x})["q"]).max())


def outcome(old, new, kind: str, n_in: int, preservable: bool) -> str:
    """preserved | refused (an ambiguous pairing) | changed (a non-preservable edit, reported so) |
    wrong (anything else: an error is not a refusal)."""
    try:
        r = S.surgery(old, new)
    except S.SurgeryError as exc:
        return "refused" if "ambiguous pairing" in str(exc) else f"wrong: {exc}"
    d = own_diff(old, r.model, kind, n_in)
    claims = r.plan.expected_preserved and r.verification.preserved
    if d < TOL:
        return "preserved"
    if preservable or claims:      # a preservable edit not preserved, or a false claim
        return "wrong"
    return "changed"


def check_case(c: Case, seed: int) -> str:
    if c.kind == "branch":
        old = build_branches(c.old[0], c.chains[0], c.old[1], c.old_names, seed)
        new = build_branches(c.new[0], c.chains[1], c.new[1], c.new_names, seed + 1)
        return outcome(old, new, "dense", c.old[0], c.preservable)
    old = build(c.kind, c.old, c.old_names, seed)
    new = build(c.kind, c.new, c.new_names, seed + 1)
    return outcome(old, new, c.kind, c.old[0], c.preservable)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(st.data(), st.integers(0, 2 ** 16))
def test_helper_stacks(data, seed):
    c = make_case(lambda opts: data.draw(st.sampled_from(opts)))
    got = check_case(c, seed)
    assert not got.startswith("wrong"), (c, got)
    if c.preservable:   # only parallel branches can be ambiguous: a chain always has a reading
        assert got == "preserved" or c.kind == "branch" and got == "refused", (c, got)


# -- a few torch ones: nn.Sequential with its own numbering, both names shifted by the edit ------

def _torch_seq(widths, seed, conv=False):
    import torch
    from torch import nn
    torch.manual_seed(seed)
    mods = []
    n = len(widths) - 1
    for i, (a, b) in enumerate(zip(widths, widths[1:])):
        if conv and i < n - 1:
            mods.append(nn.Conv2d(a, b, 3, padding=1))
        else:
            if conv and i == n - 1:
                mods += [nn.AdaptiveAvgPool2d(1), nn.Flatten()]
            mods.append(nn.Linear(a, b))
        if i < n - 1:
            mods.append(nn.ReLU())
    return nn.Sequential(*mods).eval()


@pytest.mark.parametrize("seed", range(6))
def test_torch_sequential_random_insert(seed):
    import torch
    rng = random.Random(seed)
    conv = seed % 2 == 1
    c = make_case(rng.choice)
    while not c.preservable or c.kind == "branch" or any(e.startswith("widen") for e in c.edits) and conv:
        c = make_case(rng.choice)
    old_m, new_m = _torch_seq(c.old, seed, conv), _torch_seq(c.new, seed + 1, conv)
    x = torch.zeros(2, c.old[0], 5, 5) if conv else torch.zeros(2, c.old[0])
    old, new = torch_export(old_m, (x,), dynamo=False), torch_export(new_m, (x,), dynamo=False)
    got = outcome(old, new, "conv" if conv else "dense", c.old[0], True)
    assert got == "preserved", (c, got)
