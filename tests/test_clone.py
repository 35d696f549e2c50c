"""--init clone (Net2WiderNet): new hidden units copy old units, the weights reading them are shared.

Slow (about 25 s of CPU): LSTM, LayerNorm and GPT-2 pairs under both torch exporters, and
benchmarks/gpt2_clone.py's smoke run in a fresh interpreter."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper
from torch import nn

import onnx_surgery as S
from helpers import compare_shared, dense_model, forked_cli, torch_export

IN4 = ["0", "1", "2", "3"]


def arrays(model):
    return {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}


def test_wider_mlp_is_exact_and_units_are_copies():
    old = dense_model([4, 8, 8, 3], seed=0)
    new = dense_model([4, 16, 12, 3], seed=1)   # factors 2 and 1.5: a dense stack is exact for any factor
    res = S.surgery(old, new, init="clone")
    assert res.plan.expected_preserved and res.verification.preserved
    assert compare_shared(old, res.model, old_units=IN4, new_units=IN4) < 1e-5
    w_old, w = arrays(old), arrays(res.model)
    # new unit 8 + j of fc0 copies unit j; fc1 reads both copies with half the old weight
    np.testing.assert_array_equal(w["fc0.w"][8:], w_old["fc0.w"])
    np.testing.assert_array_equal(w["fc0.b"][8:], w_old["fc0.b"])
    np.testing.assert_allclose(w["fc1.w"][:8, :8] * 2, w_old["fc1.w"])
    np.testing.assert_allclose(w["fc1.w"][:8, 8:] * 2, w_old["fc1.w"])
    # fc1 grew 8 -> 12: units 8..11 copy units 0..3, and fc2 reads those with half the weight
    np.testing.assert_allclose(w["fc2.w"][:, :4] * 2, w_old["fc2.w"][:, :4])
    np.testing.assert_allclose(w["fc2.w"][:, 4:8], w_old["fc2.w"][:, 4:8])


def test_preserve_differs_from_clone():
    old = dense_model([4, 8, 3], seed=0)
    new = dense_model([4, 16, 3], seed=1)
    pres, clone = S.surgery(old, new), S.surgery(old, new, init="clone")
    assert not np.any(arrays(pres.model)["fc1.w"][:, 8:])           # preserve: zero outgoing weights
    assert np.all(arrays(clone.model)["fc1.w"][:, 8:] != 0)         # clone: shared ones


def test_noise_breaks_symmetry_and_is_reported():
    old = dense_model([4, 8, 3], seed=0)
    new = dense_model([4, 16, 3], seed=1)
    res = S.surgery(old, new, init="clone", noise=0.01)
    assert not res.plan.expected_preserved
    assert any("--noise 0.01" in r for r in res.plan.reasons)
    w = arrays(res.model)["fc0.w"]
    assert not np.array_equal(w[8:], w[:8])
    assert np.abs(w[8:] - w[:8]).max() < 0.1 * np.abs(w[:8]).max()
    d = compare_shared(old, res.model, old_units=IN4, new_units=IN4)
    assert 0 < d < 0.1


class NormMLP(nn.Module):
    """A residual stream through LayerNorm: fc_in writes it, block adds to it, head reads it."""

    def __init__(self, d=8, h=16):
        super().__init__()
        self.fc_in = nn.Linear(4, d)
        self.ln = nn.LayerNorm(d)
        self.block = nn.Sequential(nn.Linear(d, h), nn.ReLU(), nn.Linear(h, d))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, 3)

    def forward(self, obs):
        x = self.fc_in(obs)
        x = x + self.block(self.ln(x))
        return self.head(self.ln_f(x))


def _trained(module, seed):
    torch.manual_seed(seed)
    m = module
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.3)   # norms' gains and biases away from 1 and 0
    return m.eval()


@pytest.mark.parametrize("dynamo", [False, True])
def test_layernorm_residual_stream_doubled_is_exact(dynamo):
    x = (torch.zeros(2, 4),)
    old = torch_export(_trained(NormMLP(8, 16), 0), x, dynamo=dynamo)
    new = torch_export(_trained(NormMLP(16, 32), 1), x, dynamo=dynamo)
    res = S.surgery(old, new, init="clone")
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.preserved
    assert compare_shared(old, res.model, old_units=IN4, new_units=IN4) < 1e-5
    # preserve cannot be exact here: zero units change the norm's statistics
    assert not S.plan(old, new).expected_preserved


def test_non_integer_factor_under_a_norm_is_not_expected_to_preserve():
    x = (torch.zeros(2, 4),)
    old = torch_export(_trained(NormMLP(8, 16), 0), x, dynamo=False)
    new = torch_export(_trained(NormMLP(12, 16), 1), x, dynamo=False)
    res = S.surgery(old, new, init="clone")
    assert not res.plan.expected_preserved
    assert any("integer growth factor" in r for r in res.plan.reasons)
    assert compare_shared(old, res.model, old_units=IN4, new_units=IN4) > 1e-4


class ConvNet(nn.Module):
    def __init__(self, c=4, h=8):
        super().__init__()
        self.conv1 = nn.Conv2d(2, c, 3, padding=1)
        self.bn = nn.BatchNorm2d(c)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)
        self.fc = nn.Linear(c * 4 * 4, h)
        self.out = nn.Linear(h, 3)

    def forward(self, obs):
        x = torch.relu(self.bn(self.conv1(obs)))
        x = torch.relu(self.conv2(x))
        return self.out(torch.relu(self.fc(x.flatten(1))))


def test_wider_conv_with_batchnorm_and_flatten_is_exact():
    x = (torch.zeros(2, 2, 4, 4),)
    old = torch_export(_trained(ConvNet(4, 8), 0), x, dynamo=False)
    new = torch_export(_trained(ConvNet(8, 16), 1), x, dynamo=False)
    res = S.surgery(old, new, init="clone")
    assert res.plan.expected_preserved and res.verification.preserved
    d = compare_shared(old, res.model, old_units=["0", "1"], new_units=["0", "1"], shape_rest=(4, 4), in_axis=1)
    assert d < 1e-5


class Rec(nn.Module):
    def __init__(self, h=8):
        super().__init__()
        self.lstm = nn.LSTM(3, h, batch_first=True)
        self.head = nn.Linear(h, 2)

    def forward(self, obs):
        y, _ = self.lstm(obs)
        return self.head(y)


@pytest.mark.parametrize("dynamo", [False, True])
def test_wider_lstm_is_exact(dynamo):
    x = (torch.zeros(2, 5, 3),)
    old = torch_export(_trained(Rec(8), 0), x, dynamo=dynamo)
    new = torch_export(_trained(Rec(16), 1), x, dynamo=dynamo)
    res = S.surgery(old, new, init="clone")
    assert res.plan.expected_preserved and res.verification.preserved, res.plan.reasons
    rng = np.random.default_rng(3)
    feed = {"obs": rng.standard_normal((2, 5, 3)).astype(np.float32)}
    from helpers import run
    a, b = run(old, feed)["q"], run(res.model, feed)["q"]
    assert np.abs(a - b).max() < 1e-5


def test_cli_clone_and_noise(tmp_path):
    old, new = tmp_path / "old.onnx", tmp_path / "new.onnx"
    onnx.save(dense_model([4, 8, 3], seed=0), old)
    onnx.save(dense_model([4, 16, 3], seed=1), new)
    out = tmp_path / "out.onnx"
    cmd = [old, new, "-o", out]
    r = forked_cli(*cmd, "--init", "clone")
    assert r.returncode == 0, r.stderr
    assert "init clone: expected to preserve" in r.stdout and "PRESERVED" in r.stdout
    r = forked_cli(*cmd, "--init", "clone", "--noise", "0.05", "--dry-run")
    assert r.returncode == 0 and "--noise 0.05" in r.stdout
    for bad in (["--noise", "0.1"], ["--init", "clone", "--noise", "-1"], ["--init", "clone", "--noise", "nan"]):
        out2 = tmp_path / "bad.onnx"
        r = forked_cli(*cmd[:-1], out2, *bad)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--noise" in r.stderr, (bad, r.stderr)
        assert not out2.exists()


def test_gpt2_clone_benchmark_smoke(tmp_path):
    """benchmarks/gpt2_clone.py --smoke: its GPT-2 graph (onnx.helper) grown twice as wide, exact."""
    import json
    from pathlib import Path
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "gpt2_clone.py"
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, str(script), "--smoke", "--work", str(tmp_path), "--json", str(out)],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["verify"]["expected"] and res["verify"]["preserved"] and res["verify"]["max_abs_diff"] < 1e-4
    assert res["new_params"] > 3 * res["old_params"] and res["surgery"]["wall"] > 0 and res["floor"]["rss"] > 0
