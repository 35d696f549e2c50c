"""The suite's dynamo export cache (tests/export_cache.py): what changes a trace changes the key,
and a hit gives the bytes a fresh export gives."""
from __future__ import annotations

import functools

import export_cache
import pytest
import torch
from torch import nn

from onnx_surgery.converters import torch as ct


def key(module: nn.Module, *args: torch.Tensor, **options: object) -> str:
    return export_cache.export_key(module, args or (torch.zeros(2, 4),), None, dict(options))


def mlp(eps: float = 1e-5) -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(4, 8), nn.LayerNorm(8, eps=eps), nn.ReLU(), nn.Linear(8, 2)).eval()


def scaled(k: float) -> nn.Module:
    class Scaled(nn.Module):  # the same source for every k: only its closure tells them apart
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x * k

    return Scaled().eval()


def test_the_same_module_gives_the_same_key() -> None:
    assert key(mlp()) == key(mlp())


@pytest.mark.parametrize("change", ["weights", "attribute", "closure", "input shape", "option", "mode", "switch"])
def test_what_changes_a_trace_changes_the_key(change: str) -> None:
    base = key(mlp())
    if change == "weights":
        other = mlp()
        with torch.no_grad():
            other[0].weight[0, 0] += 1
        assert key(other) != base
    elif change == "attribute":  # not in the state_dict
        assert key(mlp(eps=1e-3)) != base
    elif change == "closure":
        assert key(scaled(2.0)) != key(scaled(3.0))
    elif change == "input shape":
        assert key(mlp(), torch.zeros(3, 4)) != base
    elif change == "option":
        assert key(mlp(), opset_version=18) != key(mlp(), opset_version=20)
    elif change == "mode":
        assert key(mlp().train()) != base
    else:
        before = torch.backends.mha.get_fastpath_enabled()
        torch.backends.mha.set_fastpath_enabled(not before)
        try:
            assert key(mlp()) != base
        finally:
            torch.backends.mha.set_fastpath_enabled(before)


def test_a_context_variable_counts_by_its_value() -> None:
    import contextvars
    m = mlp()
    m.flag = contextvars.ContextVar("flag", default=False)  # as transformers' attention modules hold one
    unset = key(m)
    token = m.flag.set(True)
    try:
        assert key(m) != unset
    finally:
        m.flag.reset(token)
    assert key(m) == unset


def test_a_value_without_plain_state_is_not_cached() -> None:
    m = mlp()
    m.lock = functools.partial(print, file=None)  # a builtin partial hashes; a lock object does not
    key(m)
    import threading
    m.lock = threading.Lock()
    with pytest.raises(export_cache.Unfingerprintable):
        key(m)


def test_an_rnn_is_keyed_by_its_weights() -> None:
    """torch's RNN modules hold weak references to their own parameters (_flat_weight_refs): a weak
    reference counts by what it refers to, so an LSTM is cached (its dynamo export is the suite's
    slowest small one) and its weights still tell two apart."""
    def lstm() -> nn.Module:
        torch.manual_seed(0)
        return nn.LSTM(3, 4, batch_first=True).eval()

    x = torch.zeros(2, 3, 3)
    base = key(lstm(), x)
    assert key(lstm(), x) == base
    other = lstm()
    with torch.no_grad():
        other.weight_hh_l0[0, 0] += 1
    assert key(other, x) != base


def test_a_hit_gives_the_bytes_of_a_fresh_export(tmp_path) -> None:
    from torch.onnx._internal.exporter import _core

    export = getattr(_core.export, "uncached", _core.export)
    cached = export_cache.cached(export, tmp_path)
    saved = _core.export
    models = []
    try:
        for step in ("fresh", "miss", "hit"):
            _core.export = export if step == "fresh" else cached
            models.append(ct.export(mlp(), (torch.zeros(2, 4),), input_names=["obs"], output_names=["q"]))
    finally:
        _core.export = saved
    assert len(list(tmp_path.glob("*.onnx"))) == 1
    fresh, miss, hit = (m.SerializeToString() for m in models)
    assert fresh == miss == hit
