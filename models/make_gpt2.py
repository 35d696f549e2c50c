"""Make the tiny GPT-2 pair in models/: gpt2_tiny.onnx (n_embd 32, 2 layers, 2 heads, vocab 64,
trained briefly to continue a counting sequence) and gpt2_tiny_wide.onnx (n_embd 64, 4 heads:
twice the width, head_dim 16 kept, freshly initialised). Both are Hugging Face GPT2LMHeadModel
built from a config (no download), exported with converters.torch (dynamo exporter).

    python models/make_gpt2.py        # rewrites models/gpt2_tiny*.onnx (about a minute)
    onnx-surgery models/gpt2_tiny.onnx models/gpt2_tiny_wide.onnx --init clone --atol 1e-4 -o wide.onnx
"""
from __future__ import annotations

import sys
import tempfile
import warnings
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
warnings.filterwarnings("ignore")

from onnx_surgery.converters import torch as ct  # noqa: E402

VOCAB, SEQ = 64, 16


class Logits(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.m = model

    def forward(self, ids):
        return self.m(input_ids=ids, use_cache=False).logits


def gpt2(n_embd: int, n_head: int, seed: int) -> Logits:
    from onnx_surgery.converters.torchvision_shim import prepare
    prepare()  # transformers imports torchvision, a CUDA build beside the CPU torch
    from transformers import GPT2Config, GPT2LMHeadModel
    torch.manual_seed(seed)
    cfg = GPT2Config(n_embd=n_embd, n_layer=2, n_head=n_head, vocab_size=VOCAB, n_positions=64, n_inner=4 * n_embd)
    return Logits(GPT2LMHeadModel(cfg))


def train(model: Logits, steps: int = 200) -> float:
    """Next-token prediction on sequences that count up by a random step (mod VOCAB)."""
    g = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    model.train()
    for _ in range(steps):
        start = torch.randint(0, VOCAB, (32, 1), generator=g)
        step = torch.randint(1, 4, (32, 1), generator=g)
        seq = (start + step * torch.arange(SEQ + 1)) % VOCAB
        logits = model(seq[:, :-1])
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, VOCAB), seq[:, 1:].reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return float(loss)


def save(model: Logits, name: str) -> None:
    example = torch.arange(8).reshape(1, 8).repeat(2, 1)
    with tempfile.TemporaryDirectory() as tmp:   # the exporter may leave files beside its output
        onnx_model = ct.export(model.eval(), (example,), input_names=["ids"], output_names=["logits"],
                               dynamic_axes={"ids": {1: "seq"}})
        path = Path(tmp) / name
        ct.C.save_model(onnx_model, path)
        (HERE / name).write_bytes(path.read_bytes())


def main() -> int:
    old = gpt2(32, 2, seed=0)
    loss = train(old)
    save(old, "gpt2_tiny.onnx")
    save(gpt2(64, 4, seed=1).eval(), "gpt2_tiny_wide.onnx")
    print(f"wrote models/gpt2_tiny.onnx (trained, final loss {loss:.3f}) and models/gpt2_tiny_wide.onnx")
    return 0


if __name__ == "__main__":
    sys.exit(main())
