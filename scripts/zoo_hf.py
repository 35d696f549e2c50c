"""The zoo sweep's Hugging Face catalogue: models from their default configurations (random
weights, nothing downloads), two layers unless the table says otherwise (the sweep's time on a
shared 2-core machine), with tokens added, a wider FFN, more labels, and a 2x clone for the
families HyperCloning covers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from zoo_cases import Case, Model, images, seeded, token_ids

from onnx_surgery.converters.torchvision_shim import import_torchvision

LAYERS = 2     # per stack, in the full sweep
# the families whose default configurations are 3.8B-20B models: one layer at the published width,
# heads and vocabulary (two OOM-killed the sweep's child in 24 GiB shared with other work)
ONE_LAYER = ("pythia", "llama", "mistral", "qwen2", "gemma", "olmo", "phi3")


@dataclass(frozen=True)
class Family:
    config: str                 # transformers config class
    model: str                  # transformers model class
    kind: str                   # lm, mlm, cls, t5, whisper, vision, clip_text, clip_vision
    layers: tuple[str, ...]     # config fields holding the depth
    ffn: tuple[str, ...]        # config fields holding the FFN width
    clone: tuple[str, ...] = ()  # config fields doubled by the 2x clone


_LM_CLONE = ("hidden_size", "intermediate_size", "num_attention_heads", "num_key_value_heads")
HF: dict[str, Family] = {
    "gpt2": Family("GPT2Config", "GPT2LMHeadModel", "lm", ("n_layer",), ("n_inner",)),
    "pythia": Family("GPTNeoXConfig", "GPTNeoXForCausalLM", "lm", ("num_hidden_layers",), ("intermediate_size",),
                     ("hidden_size", "intermediate_size", "num_attention_heads")),
    "opt": Family("OPTConfig", "OPTForCausalLM", "lm", ("num_hidden_layers",), ("ffn_dim",),
                  ("hidden_size", "ffn_dim", "num_attention_heads", "word_embed_proj_dim")),
    "llama": Family("LlamaConfig", "LlamaForCausalLM", "lm", ("num_hidden_layers",), ("intermediate_size",), _LM_CLONE),
    "mistral": Family("MistralConfig", "MistralForCausalLM", "lm", ("num_hidden_layers",), ("intermediate_size",)),
    "qwen2": Family("Qwen2Config", "Qwen2ForCausalLM", "lm", ("num_hidden_layers",), ("intermediate_size",)),
    "phi3": Family("Phi3Config", "Phi3ForCausalLM", "lm", ("num_hidden_layers",), ("intermediate_size",)),
    "gemma": Family("GemmaConfig", "GemmaForCausalLM", "lm", ("num_hidden_layers",), ("intermediate_size",),
                    _LM_CLONE),
    "olmo": Family("OlmoConfig", "OlmoForCausalLM", "lm", ("num_hidden_layers",), ("intermediate_size",), _LM_CLONE),
    "bert": Family("BertConfig", "BertForMaskedLM", "mlm", ("num_hidden_layers",), ("intermediate_size",)),
    "roberta": Family("RobertaConfig", "RobertaForMaskedLM", "mlm", ("num_hidden_layers",), ("intermediate_size",)),
    "distilbert": Family("DistilBertConfig", "DistilBertForMaskedLM", "mlm", ("n_layers",), ("hidden_dim",)),
    "t5": Family("T5Config", "T5ForConditionalGeneration", "t5", ("num_layers", "num_decoder_layers"), ("d_ff",)),
    "whisper": Family("WhisperConfig", "WhisperForConditionalGeneration", "whisper",
                      ("encoder_layers", "decoder_layers"), ("encoder_ffn_dim", "decoder_ffn_dim")),
    "vit": Family("ViTConfig", "ViTForImageClassification", "vision", ("num_hidden_layers",), ("intermediate_size",)),
    "clip_text": Family("CLIPTextConfig", "CLIPTextModel", "clip_text", ("num_hidden_layers",),
                        ("intermediate_size",)),
    "clip_vision": Family("CLIPVisionConfig", "CLIPVisionModel", "clip_vision", ("num_hidden_layers",),
                          ("intermediate_size",)),
}
# sequence classification heads for the "labels" surgery
LABELS = {"bert": "BertForSequenceClassification", "roberta": "RobertaForSequenceClassification",
          "distilbert": "DistilBertForSequenceClassification", "vit": "ViTForImageClassification"}
SMOKE = {"gpt2": dict(n_embd=32, n_head=2, n_inner=64, vocab_size=96, n_positions=32)}


class Outputs(torch.nn.Module):
    """A HF model returning one tensor (the exporters want tensors out)."""

    def __init__(self, model: torch.nn.Module, kind: str) -> None:
        super().__init__()
        self.m, self.kind = model, kind

    def forward(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        args = (x, y)
        if self.kind in ("lm", "t5", "whisper"):
            kw: dict[str, Any] = {"use_cache": False}
            if self.kind == "t5":
                kw.update(input_ids=args[0], decoder_input_ids=args[0])
            elif self.kind == "whisper":
                kw.update(input_features=args[0], decoder_input_ids=args[1])
            else:
                kw.update(input_ids=args[0])
            return self.m(**kw).logits
        if self.kind in ("vision", "clip_vision"):
            out = self.m(pixel_values=args[0])
        else:
            out = self.m(input_ids=args[0])
        return out.logits if hasattr(out, "logits") else out.last_hidden_state


def _config(name: str, smoke: bool, change: dict[str, Any]) -> Any:
    import_torchvision()   # transformers imports torchvision when it is installed
    import transformers
    fam = HF[name]
    cfg = getattr(transformers, fam.config)(**(SMOKE.get(name, {}) if smoke else {}))
    for f in fam.layers:
        setattr(cfg, f, 1 if smoke or name in ONE_LAYER else min(LAYERS, getattr(cfg, f)))
    if name == "gpt2" and cfg.n_inner is None:
        cfg.n_inner = 4 * cfg.n_embd
    for f, v in change.items():
        setattr(cfg, f, v(getattr(cfg, f)) if callable(v) else v)
    return cfg


def _build(name: str, smoke: bool, change: dict[str, Any], model: str | None = None) -> Any:
    def make() -> torch.nn.Module:
        import transformers
        cfg = _config(name, smoke, change)
        return Outputs(getattr(transformers, model or HF[name].model)(cfg), HF[name].kind)
    return seeded(make)


def _inputs(name: str, smoke: bool) -> tuple[Any, tuple[str, ...], dict | None]:
    cfg = _config(name, smoke, {})
    kind = HF[name].kind
    if kind in ("vision", "clip_vision"):
        return images(cfg.image_size), ("pixels",), None
    if kind == "whisper":
        frames = 2 * cfg.max_source_positions

        def whisper(seed: int, new: bool) -> tuple:
            g = torch.Generator().manual_seed(seed)
            feats = torch.randn(2, cfg.num_mel_bins, frames, generator=g)
            return feats, torch.from_numpy(np.random.default_rng(seed).integers(0, cfg.vocab_size, (2, 8)))
        return whisper, ("features", "ids"), {"ids": {1: "seq"}}
    return token_ids(cfg.vocab_size), ("ids",), {"ids": {1: "seq"}}


def _hf_cases(name: str, smoke: bool) -> list[Case]:
    fam = HF[name]
    inputs, names, axes = _inputs(name, smoke)

    def case(surgery: str, change: dict[str, Any], init: str = "preserve", model: str | None = None,
             old_change: dict[str, Any] | None = None) -> Case:
        return Case(surgery, _build(name, smoke, old_change or {}, model), _build(name, smoke, change, model), inputs,
                    init=init, input_names=names, dynamic_axes=axes, atol=1e-4 if init == "clone" else 1e-5)

    cases = []
    if fam.kind in ("lm", "mlm", "t5", "whisper"):
        cases.append(case("tokens +8", {"vocab_size": lambda v: v + 8}))
    cases.append(case("FFN x1.5", {f: lambda v: v * 3 // 2 for f in fam.ffn}))
    if name in LABELS:
        cases.append(case("labels 2->4", {"num_labels": 4}, model=LABELS[name], old_change={"num_labels": 2}))
    if fam.clone:
        cases.append(case("2x clone", {f: lambda v: 2 * v for f in fam.clone}, init="clone"))
    return cases


def hf_models(smoke: bool) -> list[Model]:
    names = list(SMOKE) if smoke else list(HF)
    def note(name: str) -> str:
        if smoke:
            return "smoke: 1 layer, 32 wide"
        if name in ONE_LAYER:
            import_torchvision()   # transformers imports torchvision when it is installed
            import transformers
            fam = HF[name]
            full = getattr(getattr(transformers, fam.config)(), fam.layers[0])
            return f"1 of {full} layers (memory), published width, heads and vocabulary"
        return f"{LAYERS} layers per stack"
    return [Model("hf", n, lambda s, n=n: _hf_cases(n, s), note(n)) for n in names]
