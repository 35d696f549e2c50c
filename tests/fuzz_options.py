"""Fuzzing the options and attention graphs: a valid (old, new) pair, drawn options, the public API.

A case draws a pair (the MLP seeds of test_fuzz, or an attention pair: heads split and merged, a
causal mask, an embedding table tied to the output projection), then every option of a surgery:
--init, --new-units, --perturb, --noise, --pair, --rename, --samples, --seed, --atol, --rtol,
--pairing, --max-bytes, each valid or drawn from the values the tool must refuse. It runs

    onnx_surgery.surgery(old, new, **options)   (with verification)

and checks what the code promises: a drawn value outside an option's range is refused with a
SurgeryError before anything runs; nothing else but a SurgeryError escapes; a PRESERVED
verification compared at least one unit on at least one sample; a surgery expected to preserve
whose verification passed really reproduces the old outputs on fresh samples (our own
onnxruntime run, not the tool's).

Cases are drawn from a RandomChooser seeded per case (test_fuzz.RandomChooser): case k is the same
here, in tests/test_fuzz.py and in `scripts/fuzz_long.py --options --seed k --cases 1`.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import onnx

import onnx_surgery
from onnx_surgery.errors import SurgeryError

T = 4   # tokens per sample in the attention pairs


# --------------------------------------------------------------------------
# attention pairs (torch's legacy exporter: the head split goes through Shape/Gather/Div, so the
# shape probe runs too)

def attention_modules():
    import torch
    from torch import nn

    class SelfAttention(nn.Module):
        """Entity tokens -> Linear -> MultiheadAttention (optionally causal) with a residual -> mean -> Q."""

        def __init__(self, nf: int, d: int, heads: int, actions: int, causal: bool):
            super().__init__()
            self.emb = nn.Linear(nf, d)
            self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
            self.head = nn.Linear(d, actions)
            mask = torch.triu(torch.full((T, T), float("-inf")), 1) if causal else None
            self.register_buffer("mask", mask)

        def forward(self, obs):
            x = self.emb(obs)
            a, _ = self.attn(x, x, x, need_weights=False, attn_mask=self.mask)
            return self.head((x + a).mean(1))

    class TiedTokens(nn.Module):
        """Token ids -> Embedding -> attention -> logits through the same table (tied)."""

        def __init__(self, vocab: int, d: int, heads: int):
            super().__init__()
            self.wte = nn.Embedding(vocab, d)
            self.attn = nn.MultiheadAttention(d, heads, batch_first=True)

        def forward(self, ids):
            x = self.wte(ids)
            a, _ = self.attn(x, x, x, need_weights=False)
            return (x + a) @ self.wte.weight.T

    return torch, SelfAttention, TiedTokens


_ATTENTION: dict[str, tuple[bytes, bytes]] = {}


def attention_pairs() -> dict[str, tuple[bytes, bytes]]:
    """Serialized (old, new) attention pairs, built once per process (about 3 s)."""
    if _ATTENTION:
        return _ATTENTION
    from helpers import torch_export
    torch, SelfAttention, TiedTokens = attention_modules()
    torch.backends.mha.set_fastpath_enabled(False)   # the fused kernels have no ONNX export
    specs = {
        # more heads of the same head dim (2 x 4 -> 4 x 4), one more feature, one more action
        "attn_heads": (lambda: SelfAttention(3, 8, 2, 2, False), lambda: SelfAttention(4, 16, 4, 3, False), 3, 4),
        # the same under a causal mask
        "attn_mask": (lambda: SelfAttention(3, 8, 2, 2, True), lambda: SelfAttention(3, 16, 4, 2, True), 3, 3),
        # a merge the other way: 4 heads -> 2 (not expected to preserve)
        "attn_merge": (lambda: SelfAttention(3, 16, 4, 2, False), lambda: SelfAttention(3, 8, 2, 2, False), 3, 3),
    }
    for i, (name, (make_old, make_new, nf_old, nf_new)) in enumerate(specs.items()):
        torch.manual_seed(100 + i)
        old = torch_export(make_old().eval(), (torch.randn(2, T, nf_old),), dynamo=False)
        new = torch_export(make_new().eval(), (torch.randn(2, T, nf_new),), dynamo=False)
        _ATTENTION[name] = (old.SerializeToString(), new.SerializeToString())
    torch.manual_seed(200)
    ids = torch.zeros(2, T, dtype=torch.long)
    old = torch_export(TiedTokens(10, 8, 2).eval(), (ids,), dynamo=False, inputs=("ids",), outputs=("logits",))
    new = torch_export(TiedTokens(12, 16, 4).eval(), (ids,), dynamo=False, inputs=("ids",), outputs=("logits",))
    _ATTENTION["attn_tied"] = (old.SerializeToString(), new.SerializeToString())
    return _ATTENTION


# --------------------------------------------------------------------------
# drawn options: valid values, and values the tool must refuse (the oracle knows which)

BAD_COUNTS = [0, -1, -64, 2.5, True, "4", float("nan")]
BAD_REALS = [-1e-3, -1.0, float("nan"), float("inf"), -float("inf"), "0.1", None, True]
BAD_SEEDS = [-1, 1.5, "0", None, False]
BAD_BYTES = [0, -1, 1.0, "1000", True]


def draw_options(c, old: onnx.ModelProto, new: onnx.ModelProto) -> tuple[dict, str | None]:
    """Keyword arguments of surgery() and, when one of them is out of range, which one (it must be refused)."""
    kw: dict = {}
    bad: str | None = None

    def maybe_bad(key: str, good, bads: list):
        nonlocal bad
        if bad is None and c.bool(0.08):
            bad = key
            return c.choice(bads)
        return good

    kw["init"] = c.choice(["preserve", "preserve", "keep", "clone"])
    if kw["init"] == "clone" and c.bool(0.5):
        kw["noise"] = maybe_bad("noise", c.choice([0.0, 1e-3, 0.05]), BAD_REALS)
    elif kw["init"] != "clone" and c.bool(0.05):
        kw["noise"], bad = (0.1, "noise") if bad is None else (0.0, bad)   # noise without clone
    kw["new_units"] = c.choice(["keep", "keep", "zero", "mean", "copy:0", "copy:1"])
    if c.bool(0.2):
        kw["perturb"] = c.choice(["small:0.01", "small:1e-4", "shrink:0.8:0.2", "shrink:1:0", "none"])
    if c.bool(0.7):
        kw["samples"] = maybe_bad("samples", c.choice([1, 2, 4, 7, 16]), BAD_COUNTS)
    kw["seed"] = maybe_bad("seed", c.int(0, 2**31), BAD_SEEDS)
    kw["atol"] = maybe_bad("atol", c.choice([1e-5, 1e-4, 0.0, 1e-2]), BAD_REALS)
    kw["rtol"] = maybe_bad("rtol", c.choice([1e-5, 0.0, 1e-3]), BAD_REALS)
    kw["pairing"] = c.choice(["auto", "auto", "ids", "names"])
    if c.bool(0.15):
        kw["max_bytes"] = maybe_bad("max_bytes", c.choice([1 << 30, 1 << 20, 10]), BAD_BYTES)
    layer_old = _layer_names(old)
    layer_new = _layer_names(new)
    if c.bool(0.25) and layer_old and layer_new:
        pairs = {}
        for _ in range(c.int(1, 2)):
            pairs[c.choice(layer_old + ["ghost"])] = c.choice(layer_new + ["ghost"])
        if bad is None and len(pairs) == 1 and c.bool(0.4):   # one new layer twice
            k = next(iter(pairs))
            pairs[k + "_other" if k + "_other" not in pairs else "x"] = pairs[k]
            bad = "pairs"
        kw["pairs"] = pairs
    ports_new = [i.name for i in new.graph.input] + [o.name for o in new.graph.output]
    ports_old = [i.name for i in old.graph.input] + [o.name for o in old.graph.output]
    if c.bool(0.2):
        ren = {c.choice(ports_new + ["ghost"]): c.choice(ports_old + ["ghost"])}
        if bad is None and c.bool(0.4):   # two new ports for one old one
            k, v = next(iter(ren.items()))
            ren[k + "2"] = v
            bad = "rename"
        kw["rename"] = ren
    return kw, bad


def _layer_names(m: onnx.ModelProto) -> list[str]:
    """Candidate layer ids: what the exporters name layers by (module paths of the weights)."""
    names = {t.name.rsplit(".", 1)[0] for t in m.graph.initializer if "." in t.name}
    return sorted(n for n in names if n)


# --------------------------------------------------------------------------
# one case

def make_pair(c, mlp_pairs: dict[str, tuple[bytes, bytes]], attention: bool = True) -> tuple[str, bytes, bytes]:
    pool = dict(mlp_pairs)
    if attention:
        pool.update(attention_pairs())
    name = c.choice(sorted(pool))
    old, new = pool[name]
    if c.bool(0.15):
        old, new = new, old   # the reversed surgery
        name += " reversed"
    return name, old, new


def run_options_case(c, folder: Path, mlp_pairs: dict[str, tuple[bytes, bytes]], attention: bool = True) -> tuple[str, list[str]]:
    """One drawn case; returns (what happened, what was drawn). Raises AssertionError (or anything
    else escaping the tool) on a finding."""
    name, old_b, new_b = make_pair(c, mlp_pairs, attention)
    old, new = onnx.load_from_string(old_b), onnx.load_from_string(new_b)
    kw, bad = draw_options(c, old, new)
    what = [f"pair {name}", f"options {kw!r}", f"bad {bad}"]
    old_p, new_p = folder / "old.onnx", folder / "new.onnx"
    old_p.write_bytes(old_b)
    new_p.write_bytes(new_b)
    try:
        result = onnx_surgery.surgery(old_p, new_p, **kw)
    except SurgeryError as exc:
        msg = str(exc)
        assert msg.strip() and "\n" not in msg, f"not a one-line message: {msg!r}"
        return ("refused " + (bad or "other")), what
    assert bad is None, f"{bad}={kw.get(bad)!r} was accepted"
    v = result.verification
    assert v is not None
    if v.preserved:
        assert v.samples >= 1 and any(o.compared > 0 for o in v.outputs), f"PRESERVED with nothing compared: {v.as_dict()}"
        assert all(math.isfinite(o.max_abs_diff) for o in v.outputs)
    out = folder / "out.onnx"
    result.save(out)
    if v.preserved and result.plan.expected_preserved and "perturb" not in kw:
        _check_independently(old, onnx.load(out), result, kw)
    return ("preserved" if v.preserved else "differs" if v.outputs else "not verified"), what


def _check_independently(old: onnx.ModelProto, new: onnx.ModelProto, result, kw: dict) -> None:
    """The tool said PRESERVED: compare the shared outputs ourselves on other samples."""
    from onnx_surgery.verify import make_feeds, session
    p = result.plan
    feeds_old, feeds_new = make_feeds(p.old, p.new, 3, 12345)
    out_old = dict(zip([o.name for o in old.graph.output], session(old).run(None, feeds_old)))
    out_new = dict(zip([o.name for o in new.graph.output], session(new).run(None, feeds_new)))
    atol, rtol = kw.get("atol", 1e-5), kw.get("rtol", 1e-5)
    for name, port in p.new.outputs.items():
        old_port = p.old.outputs.get(port.canonical)
        if old_port is None:
            continue
        a, b = out_new[name], out_old[old_port.name]
        if port.axis is not None and port.units and old_port.units:
            shared = [u for u in old_port.units if u in set(port.units)]
            a = np.take(a, [port.units.index(u) for u in shared], axis=port.axis)
            b = np.take(b, [old_port.units.index(u) for u in shared], axis=old_port.axis)
        a64, b64 = a.astype(np.float64), b.astype(np.float64)
        # (float16 outputs are compared with the dtype's own tolerance, as the tool does)
        slack = 1e-2 if a.dtype == np.float16 else 0.0
        # a margin for different samples: the tolerance was met on the tool's samples, not proven for all
        ok = np.abs(a64 - b64) <= 10 * (max(atol, slack) + max(rtol, slack) * np.abs(b64)) + 1e-4
        assert bool(np.all(ok | (np.isnan(a64) & np.isnan(b64)))), \
            f"{name}: PRESERVED, but our own run differs by {float(np.nanmax(np.abs(a64 - b64)))}"


def legacy_attention_file(folder, width: int, heads: int, seq: int) -> str:
    """nn.MultiheadAttention (3 inputs -> `width`, `heads` heads) under torch's legacy exporter,
    saved in `folder`: its head split needs the shape probe's shapes."""
    from helpers import torch_export

    torch, SelfAttention, _ = attention_modules()
    torch.backends.mha.set_fastpath_enabled(False)
    torch.manual_seed(0)
    model = torch_export(SelfAttention(3, width, heads, 2, False).eval(), (torch.randn(2, seq, 3),), dynamo=False)
    path = Path(folder) / "attn.onnx"
    onnx.save(model, path)
    return str(path)
