"""GPT-2's tied head at a vocabulary above onnxscript's 8,192-element folding limit, and its position
table under static shapes (issue 21 points 1 and 4), through the real dynamo exporter.

At such a vocabulary the head's Transpose of the embedding table stays a runtime op (the
`runtime-transposed-weights` normalisation reads it as Gemm's transB); with a static sequence length
`wpe(arange(T))` becomes a Gather over a constant index, a table read through constant positions.
Small widths keep each export quick; our own onnxruntime run compares old against result."""
from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import transformers as T

import onnx_surgery
from onnx_surgery.converters import torch as ct

VOCAB, SEQ = 9000, 8


class Logits(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.m = model

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        return self.m(input_ids=ids, use_cache=False).logits


def gpt2(seed: int, vocab: int) -> torch.nn.Module:
    cfg = T.GPT2Config(n_embd=32, n_layer=1, n_head=2, n_inner=64, vocab_size=vocab, n_positions=512)
    torch.manual_seed(seed)
    return Logits(T.GPT2LMHeadModel(cfg)).eval()


@pytest.mark.parametrize("static", [False, True], ids=["dynamic-seq", "static-shapes"])
def test_tokens_added_to_a_tied_head_at_real_vocabulary(tmp_path, static):
    ids = torch.from_numpy(np.random.default_rng(0).integers(0, VOCAB, (2, SEQ)))
    axes = None if static else {"ids": {1: "seq"}}
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    for name, vocab, seed in (("old", VOCAB, 0), ("new", VOCAB + 100, 1)):
        ct.export(gpt2(seed, vocab), (ids,), paths[name], input_names=["ids"], output_names=["logits"],
                  dynamic_axes=axes)
    graph = onnx.load(paths["old"]).graph
    tables = {t.name for t in graph.initializer if len(t.dims) == 2 and t.dims[0] == VOCAB}
    assert any(n.op_type == "Transpose" and n.input[0] in tables for n in graph.node)  # not folded
    result = onnx_surgery.surgery(paths["old"], paths["new"], progress=False)
    result.save(paths["result"])
    kinds = {lp.id: (lp.kind, lp.status) for lp in result.plan.layers}
    assert kinds["m.transformer.wte"] == ("embedding", "transferred")
    assert kinds["m.transformer.wpe"] == ("embedding", "transferred")
    assert kinds["m.lm_head"] == ("dense", "transferred")
    assert result.plan.expected_preserved and result.verification.preserved
    probe = np.random.default_rng(3).integers(0, VOCAB, (3, SEQ))
    a = ort.InferenceSession(paths["old"]).run(None, {"ids": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"ids": probe})[0]
    assert b.shape[-1] == VOCAB + 100
    assert float(np.abs(a - b[..., :VOCAB]).max()) <= 1e-5
