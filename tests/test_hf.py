"""Hugging Face models (built from a config, random weights, no downloads) through
converters.torch (dynamo exporter): export, load_weights round trip, and surgeries.

Slow (about 55 s of CPU, 80 before the suite's export cache): dynamo exports of GPT-2, Llama and
BERT (a few seconds each, the first one in a process more), each surgery verified. `exported` keeps
a module and its export per process and the file runs on one worker (tests/conftest.py's
ONE_WORKER), so each model is exported once; tests/export_cache.py serves the traces the surgeries
repeat."""
from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
import torch
import transformers as T

from helpers import forked_cli, perturb, run  # noqa: E402

from onnx_surgery.converters import torch as ct  # noqa: E402

warnings.filterwarnings("ignore")
SEQ = 8


class Logits(torch.nn.Module):
    """A HF model returning only its logits (the exporters want tensors out)."""

    def __init__(self, model):
        super().__init__()
        self.m = model

    def forward(self, ids):
        if isinstance(self.m, T.BertPreTrainedModel):
            return self.m(input_ids=ids).logits
        return self.m(input_ids=ids, use_cache=False).logits


def gpt2(seed=0, **kw):
    cfg = dict(n_embd=16, n_layer=2, n_head=2, vocab_size=60, n_positions=16, n_inner=32)
    cfg.update(kw)
    torch.manual_seed(seed)
    return Logits(T.GPT2LMHeadModel(T.GPT2Config(**cfg))).eval()


def llama(seed=0, **kw):
    cfg = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
               vocab_size=64, max_position_embeddings=64, tie_word_embeddings=False)
    cfg.update(kw)
    torch.manual_seed(seed)
    m = T.LlamaForCausalLM(T.LlamaConfig(**cfg))
    with torch.no_grad():   # trained-looking norms: gains away from 1
        for name, p in m.named_parameters():
            if "norm" in name:
                p.add_(torch.randn_like(p) * 0.2)
    return Logits(m).eval()


def bert(seed=0, **kw):
    cfg = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=2, vocab_size=64,
               max_position_embeddings=32)
    cfg.update(kw)
    torch.manual_seed(seed)
    return Logits(T.BertForMaskedLM(T.BertConfig(**cfg))).eval()


def ids(vocab, seed=0, batch=2):
    return torch.from_numpy(np.random.default_rng(seed).integers(0, vocab, (batch, SEQ)))


@functools.lru_cache(maxsize=None)
def exported(kind, seed=0, **kw):
    module = {"gpt2": gpt2, "llama": llama, "bert": bert}[kind](seed, **kw)
    vocab = module.m.config.vocab_size
    model = ct.export(module, (ids(vocab),), input_names=["ids"], output_names=["logits"],
                      dynamic_axes={"ids": {1: "seq"}})
    return module, model


@pytest.mark.parametrize("kind", ["gpt2", "llama", "bert"])
def test_export_and_round_trip(kind):
    module, model = exported(kind)
    vocab = module.m.config.vocab_size
    x = ids(vocab, seed=5, batch=3)
    # the export holds every parameter (check=True compared it with torch); another sequence length runs too
    longer = torch.cat([x, x[:, :3]], dim=1)
    with torch.no_grad():
        ref = module(longer).numpy()
    got = run(model, {"ids": longer.numpy()})["logits"]
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=1e-4)
    # load_weights puts every value back: a perturbed model loaded into a fresh module computes what onnxruntime does
    shifted = perturb(model, 0.01)
    fresh = {"gpt2": gpt2, "llama": llama, "bert": bert}[kind](seed=7)
    ct.load_weights(fresh, shifted)
    with torch.no_grad():
        mine = fresh(x).numpy()
    np.testing.assert_allclose(mine, run(shifted, {"ids": x.numpy()})["logits"], atol=1e-5, rtol=1e-5)


def test_tied_gpt2_head_is_recorded_and_checked():
    module, model = exported("gpt2")
    import json
    meta = {p.key: p.value for p in model.metadata_props}
    entry = next(e for e in json.loads(meta["onnx_surgery.param_map"])["params"] if e["param"] == "m.transformer.wte.weight")
    assert entry["transposed_copies"] and entry["transposed_layer"] == "m.lm_head"
    # a model whose tied copies disagree cannot be loaded into one torch tensor
    import onnx
    from onnx import numpy_helper
    broken = onnx.ModelProto()
    broken.CopyFrom(model)
    t = next(i for i in broken.graph.initializer if i.name == entry["transposed_copies"][0])
    t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(t) + 1, t.name))
    with pytest.raises(ct.ConversionError, match="tied"):
        ct.load_weights(gpt2(seed=1), broken)


# --------------------------------------------------------------------------- surgeries

def _logits_old_tokens(old, new, vocab, seed=11, seq=SEQ):
    """Both models on the same token ids (below the old vocabulary); the logits of the old tokens."""
    x = np.random.default_rng(seed).integers(0, vocab, (3, seq)).astype(np.int64)
    a = run(old, {"ids": x})["logits"]
    b = run(new, {"ids": x})["logits"][..., :a.shape[-1]]
    return float(np.abs(a - b).max())


def _surgery(old, new, **kw):
    import onnx_surgery as S
    res = S.surgery(old, new, **kw)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.preserved, res.verification.as_dict()
    return res


@pytest.mark.parametrize("change", [dict(n_inner=48), dict(vocab_size=80), dict(n_positions=32)],
                         ids=["n_inner", "vocab", "positions"])
def test_gpt2_surgery_preserves(change):
    _, old = exported("gpt2")
    new_module, new = exported("gpt2", seed=1, **change)
    res = _surgery(old, new)
    assert _logits_old_tokens(old, res.model, 60) < 1e-5
    # the result loads back into the new torch module and computes what onnxruntime does
    ct.load_weights(new_module, res.model)
    x = ids(60, seed=4)
    with torch.no_grad():
        mine = new_module(x).numpy()
    np.testing.assert_allclose(mine, run(res.model, {"ids": x.numpy()})["logits"], atol=1e-5, rtol=1e-5)


def test_gpt2_twice_as_wide_with_clone():
    _, old = exported("gpt2")
    new_module, new = exported("gpt2", seed=1, n_embd=32, n_head=4, n_inner=64)   # heads cloned whole (head_dim 8)
    import onnx_surgery as S
    assert not S.plan(old, new).expected_preserved    # preserve: new zero units change every LayerNorm
    res = S.surgery(old, new, init="clone", atol=1e-4, rtol=1e-4)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.preserved
    assert _logits_old_tokens(old, res.model, 60) < 1e-4
    ct.load_weights(new_module, res.model)        # the tied table and lm_head still agree
    x = ids(60, seed=4)
    with torch.no_grad():
        mine = new_module(x).numpy()
    np.testing.assert_allclose(mine, run(res.model, {"ids": x.numpy()})["logits"], atol=1e-4, rtol=1e-4)


def test_llama_twice_as_wide_with_clone():
    """RMSNorm (Pow/ReduceMean/Sqrt/Reciprocal/Mul by its weight), rotary embeddings (rotate_half's
    Slice/Neg/Concat over head_dim) and grouped-query attention (repeat_kv's Unsqueeze/Expand/Reshape):
    query and key/value heads cloned whole, an integer factor everywhere, so it is exact."""
    _, old = exported("llama")
    new_module, new = exported("llama", seed=1, hidden_size=64, num_attention_heads=8, num_key_value_heads=4,
                               intermediate_size=96)
    import onnx_surgery as S
    res = S.surgery(old, new, init="clone", atol=1e-4, rtol=1e-4)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.preserved
    assert _logits_old_tokens(old, res.model, 64) < 1e-5
    ct.load_weights(new_module, res.model)
    x = ids(64, seed=4)
    with torch.no_grad():
        mine = new_module(x).numpy()
    np.testing.assert_allclose(mine, run(res.model, {"ids": x.numpy()})["logits"], atol=1e-5, rtol=1e-5)


def test_cli_clone_on_files(tmp_path):
    """The command on files (weights memory-mapped, shapes found by running the model)."""
    import onnx
    _, old = exported("gpt2")
    _, new = exported("gpt2", seed=1, n_embd=32, n_head=4, n_inner=64)
    onnx.save(old, tmp_path / "old.onnx")
    onnx.save(new, tmp_path / "new.onnx")
    out = tmp_path / "wide.onnx"
    r = forked_cli(tmp_path / "old.onnx", tmp_path / "new.onnx", "--init", "clone", "--atol", "1e-4", "--rtol", "1e-4",
                   "-o", out)
    assert r.returncode == 0, r.stderr
    assert "tied projection 'm.lm_head'" in r.stdout and "PRESERVED" in r.stdout
    assert _logits_old_tokens(old, onnx.load(out), 60) < 1e-4


def test_bert_wider_ffn_and_vocab():
    """A post-norm encoder: a wider intermediate layer and a larger (tied) vocabulary are exact."""
    _, old = exported("bert")
    _, new = exported("bert", seed=1, intermediate_size=64, vocab_size=80)
    res = _surgery(old, new)
    assert _logits_old_tokens(old, res.model, 64) < 1e-5
