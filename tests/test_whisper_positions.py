"""Whisper's decoder position table under dynamo with a dynamic sequence (issue 21): the rows are
read by a GatherND over position numbers computed from the sequence length, which the embedding
kind took only over a constant index; the table was in no layer, kept the new model's values, and
the plan rightly expected no preservation (tokens +8 and a wider FFN on Whisper). A GatherND over
[..., 1] row numbers reads rows like a Gather. A tiny Whisper, real exporter, our own comparison.

Slow (about 25 s of CPU): two dynamo exports."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct
from onnx_surgery.converters.torchvision_shim import import_torchvision


class Logits(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.m = model

    def forward(self, features: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        return self.m(input_features=features, decoder_input_ids=ids, use_cache=False).logits


def whisper(vocab: int) -> torch.nn.Module:
    import_torchvision()   # transformers imports torchvision when it is installed
    import transformers

    torch.manual_seed(0)   # the vocabulary changes what the position table draws: they differ
    cfg = transformers.WhisperConfig(
        vocab_size=vocab, d_model=32, encoder_layers=1, decoder_layers=1, encoder_attention_heads=2,
        decoder_attention_heads=2, encoder_ffn_dim=64, decoder_ffn_dim=64, num_mel_bins=8, max_source_positions=16,
        max_target_positions=24, pad_token_id=0, bos_token_id=1, eos_token_id=1, decoder_start_token_id=1)
    return Logits(transformers.WhisperForConditionalGeneration(cfg)).eval()


def test_whisper_decoder_positions_are_copied(tmp_path):
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    feats, ids = torch.randn(2, 8, 32), torch.randint(0, 100, (2, 8))
    for name, vocab in (("old", 100), ("new", 108)):
        ct.export(whisper(vocab), (feats, ids), paths[name], input_names=["features", "ids"], output_names=["out"],
                  dynamic_axes={"ids": {1: "seq"}}, dynamo=True)
    result = onnx_surgery.surgery(paths["old"], paths["new"], progress=False)
    result.save(paths["result"])
    assert not result.plan.reasons and result.verification.preserved
    rng = np.random.default_rng(6)
    feeds = {"features": rng.standard_normal((1, 8, 32)).astype(np.float32),
             "ids": rng.integers(0, 100, (1, 5)).astype(np.int64)}
    a = ort.InferenceSession(paths["old"]).run(None, feeds)[0]
    b = ort.InferenceSession(paths["result"]).run(None, feeds)[0]
    assert float(np.abs(a - b[..., : a.shape[-1]]).max()) <= 1e-5
