"""Attention and transformers: surgeries on torch nn.TransformerEncoder / nn.MultiheadAttention
models under both torch exporters, checked by the tool and by our own onnxruntime comparison.

Slow (about 50 s of CPU, 65 before the suite's export cache): torch's dynamo exporter traces each
transformer through torch.export, about 2 s of CPU per model, and every case exports two models
(tests/export_cache.py keeps a trace the suite repeats, and builds the exporter's registry once)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import onnx_surgery
from helpers import compare_shared, forked_cli, torch_export

T, NF = 5, 4


@pytest.fixture(autouse=True)
def _no_fastpath():
    """torch's fused transformer kernels have no ONNX export; the converter turns them off the same way."""
    before = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    yield
    torch.backends.mha.set_fastpath_enabled(before)


class Encoder(nn.Module):
    """Entities as tokens: a Linear embedding, a TransformerEncoder, mean pooling, a Q head."""

    def __init__(self, nf=NF, d=8, heads=2, ff=16, layers=1, norm_first=True, actions=2, positions=None):
        super().__init__()
        self.emb = nn.Linear(nf, d)
        self.pos = nn.Embedding(positions, d) if positions else None
        block = nn.TransformerEncoderLayer(d, heads, ff, dropout=0.0, batch_first=True, norm_first=norm_first)
        self.enc = nn.TransformerEncoder(block, layers, enable_nested_tensor=False)
        self.head = nn.Linear(d, actions)

    def forward(self, obs):
        x = self.emb(obs)
        if self.pos is not None:   # learned positions, as many as the sequence has
            x = x + self.pos.weight[: obs.shape[1]]
        return self.head(self.enc(x).mean(1))


class EntityAttention(nn.Module):
    """One nn.MultiheadAttention over entity embeddings with a residual, no norm."""

    def __init__(self, nf=NF, d=8, heads=2, actions=2):
        super().__init__()
        self.emb = nn.Linear(nf, d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.head = nn.Linear(d, actions)

    def forward(self, obs):
        x = self.emb(obs)
        a, _ = self.attn(x, x, x, need_weights=False)
        return self.head((x + a).mean(1))


def _pair(old, new, dynamo, nf_old=NF, nf_new=NF):
    torch.manual_seed(0)
    o = torch_export(old.eval(), (torch.randn(2, T, nf_old),), dynamo=dynamo)
    n = torch_export(new.eval(), (torch.randn(2, T, nf_new),), dynamo=dynamo)
    return o, n


def _exact(old, new, dynamo, nf_old=NF, nf_new=NF, **kw):
    o, n = _pair(old, new, dynamo, nf_old, nf_new)
    res = onnx_surgery.surgery(o, n, **kw)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.preserved and res.verification.max_abs_diff <= 1e-5
    units_old = [str(i) for i in range(nf_old)]
    units_new = [str(i) for i in range(nf_new)]
    diff = compare_shared(o, res.model, old_units=units_old, new_units=units_new, shape_rest=(T, nf_old))
    assert diff <= 1e-5, diff
    return res


@pytest.mark.parametrize("dynamo", [False, True])
def test_wider_feedforward(dynamo):
    torch.manual_seed(1)
    res = _exact(Encoder(ff=16), Encoder(ff=32), dynamo)
    lin1 = next(lp for lp in res.plan.layers if lp.id.endswith("linear1"))
    assert lin1.units["out"].copied == 16 and lin1.units["out"].initialised == 16


@pytest.mark.parametrize("dynamo", [False, True])
def test_more_heads_same_head_dim(dynamo):
    torch.manual_seed(2)
    res = _exact(EntityAttention(d=8, heads=2), EntityAttention(d=12, heads=3), dynamo)
    new_attn = res.plan.new.layer_by_id["attn"]
    # the packed in_proj: q, k, v blocks of heads of 4, so head 2 is new in every block
    assert new_attn.out_ids[8:12] == ["attn:0.2.0", "attn:0.2.1", "attn:0.2.2", "attn:0.2.3"]
    proj = next(lp for lp in res.plan.layers if lp.id == "attn")
    assert proj.units["out"].copied == 24 and proj.units["out"].initialised == 12


def test_one_head_to_two():
    """A single head has no head axis in the graph: its units are named head 0 all the same."""
    torch.manual_seed(3)
    _exact(EntityAttention(d=8, heads=1), EntityAttention(d=16, heads=2), False)


# -- through converters.torch (unique values at export, module names as layer ids) -------------

from onnx_surgery.converters import torch as ct  # noqa: E402


def _ct_pair(old, new, args_old, args_new, dynamo, **kw):
    o = ct.export(old, args_old, dynamo=dynamo, **kw)
    n = ct.export(new, args_new, dynamo=dynamo, **kw)
    return o, n


@pytest.mark.parametrize("dynamo", [False, True])
def test_block_added_to_pre_norm_stack_starts_at_zero(dynamo):
    torch.manual_seed(4)
    old, new = Encoder(layers=1), Encoder(layers=2)
    x = torch.randn(2, T, NF)
    o, n = _ct_pair(old, new, (x,), (x,), dynamo, output_names=["q"])
    res = onnx_surgery.surgery(o, n)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.max_abs_diff <= 1e-5
    by_id = {lp.id: lp for lp in res.plan.layers}
    assert by_id["enc.layers.1.self_attn.out_proj"].zero and by_id["enc.layers.1.linear2"].zero
    assert not by_id["enc.layers.1.linear1"].zero
    assert compare_shared(o, res.model, old_units=list("0123"), new_units=list("0123"), shape_rest=(T, NF)) <= 1e-5
    stream = [n for n in res.plan.notes if n.startswith("residual stream")]
    assert stream and all("are new" not in n for n in stream), stream   # the stream is 8 wide in both models
    ct.load_weights(new, res.model)
    assert float(new.enc.layers[1].linear2.weight.abs().max()) == 0.0
    assert float(new.enc.layers[1].self_attn.out_proj.weight.abs().max()) == 0.0
    with torch.no_grad():
        assert float((new.eval()(x) - old.eval()(x)).abs().max()) <= 1e-5


def test_block_added_to_post_norm_stack_is_not_an_identity(tmp_path):
    torch.manual_seed(5)
    x = torch.randn(2, T, NF)
    ct.export(Encoder(layers=1, norm_first=False), (x,), tmp_path / "old.onnx", dynamo=False, output_names=["q"])
    ct.export(Encoder(layers=2, norm_first=False), (x,), tmp_path / "new.onnx", dynamo=False, output_names=["q"])
    run = forked_cli(tmp_path / "old.onnx", tmp_path / "new.onnx", "-o", tmp_path / "out.onnx")
    assert run.returncode == 0, run.stderr
    assert "not expected to preserve" in run.stdout
    assert "post-norm" in run.stdout and "enc.layers.1.norm1" in run.stdout


@pytest.mark.parametrize("dynamo", [False, True])
def test_more_features_more_actions_longer_positions(dynamo):
    torch.manual_seed(6)
    old = Encoder(nf=4, actions=2, positions=T)
    new = Encoder(nf=6, actions=3, positions=T + 3)
    xo, xn = torch.randn(2, T, 4), torch.randn(2, T, 6)
    units = {"obs": ["x", "v", "theta", "omega"], "q": ["left", "right"]}
    units_new = {"obs": ["x", "v", "theta", "omega", "wind", "slope"], "q": ["left", "right", "stay"]}
    o = ct.export(old, (xo,), dynamo=dynamo, output_names=["q"], units=units)
    n = ct.export(new, (xn,), dynamo=dynamo, output_names=["q"], units=units_new)
    res = onnx_surgery.surgery(o, n)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.max_abs_diff <= 1e-5
    pos = next(lp for lp in res.plan.layers if lp.id == "pos")
    assert pos.kind == "table" and pos.status == "transferred"
    diff = compare_shared(o, res.model, old_units=units["obs"], new_units=units_new["obs"], shape_rest=(T, 4),
                          out_old_units=units["q"], out_new_units=units_new["q"])
    assert diff <= 1e-5, diff
    ct.load_weights(new, res.model)
    assert torch.equal(new.pos.weight[:T], old.pos.weight)   # the old rows; rows T.. keep their init
    with torch.no_grad():
        xz = torch.zeros(2, T, 6)
        xz[..., :4] = xo
        assert float((new.eval()(xz)[:, :2] - old.eval()(xo)).abs().max()) <= 1e-5


class CrossAttention(nn.Module):
    """Queries from one input, keys and values from another: torch cuts the packed in_proj in q / kv."""

    def __init__(self, d=8, heads=2):
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)

    def forward(self, query, memory):
        return self.attn(query, memory, memory)[0]


class Seq2Seq(nn.Module):
    """nn.Transformer (encoder + decoder, causal target mask, cross-attention) with an output head."""

    def __init__(self, d=8, heads=2, ff=16, act="relu"):
        super().__init__()
        self.tr = nn.Transformer(d, heads, 1, 1, ff, dropout=0.0, batch_first=True, activation=act)
        self.out = nn.Linear(d, 3)

    def forward(self, src, tgt):
        mask = nn.Transformer.generate_square_subsequent_mask(tgt.shape[1])
        return self.out(self.tr(src, tgt, tgt_mask=mask, tgt_is_causal=True))


@pytest.mark.parametrize("dynamo", [False, True])
def test_converter_round_trip(dynamo):
    """export, then load_weights into a fresh module: the same forward within 1e-5."""
    torch.manual_seed(7)
    cases = [(CrossAttention(), CrossAttention(), (torch.randn(2, 3, 8), torch.randn(2, T, 8))),
             (Encoder(norm_first=False, layers=2), Encoder(norm_first=False, layers=2), (torch.randn(2, T, NF),)),
             (Seq2Seq(act="gelu"), Seq2Seq(act="gelu"), (torch.randn(2, T, 8), torch.randn(2, 4, 8)))]
    for trained, fresh, args in cases:
        model = ct.export(trained, args, dynamo=dynamo)
        ct.load_weights(fresh, model)
        with torch.no_grad():
            assert float((fresh.eval()(*args) - trained.eval()(*args)).abs().max()) <= 1e-5


@pytest.mark.parametrize("dynamo", [False, True])
def test_cross_attention_more_heads_and_decoder_wider_ffn(dynamo):
    torch.manual_seed(8)
    q, m = torch.randn(2, 3, 8), torch.randn(2, T, 8)
    o, n = _ct_pair(CrossAttention(8, 2), CrossAttention(12, 3), (q, m), (torch.randn(2, 3, 12), torch.randn(2, T, 12)), dynamo)
    res = onnx_surgery.surgery(o, n)
    assert {"attn.q", "attn.kv", "attn.out_proj"} <= {lp.id for lp in res.plan.layers}
    assert res.plan.expected_preserved and res.verification.max_abs_diff <= 1e-5
    if dynamo:   # (the decoder's export through dynamo is covered by the round trip; keep the suite lean)
        return
    args = (torch.randn(2, T, 8), torch.randn(2, 4, 8))
    o, n = _ct_pair(Seq2Seq(), Seq2Seq(ff=32), args, args, dynamo)
    res = onnx_surgery.surgery(o, n)
    assert res.plan.expected_preserved and res.verification.max_abs_diff <= 1e-5


def test_head_dim_changed_is_a_plan_line():
    torch.manual_seed(9)
    o, n = _pair(EntityAttention(d=8, heads=2), EntityAttention(d=12, heads=2), dynamo=False)
    res = onnx_surgery.surgery(o, n)
    assert not res.plan.expected_preserved
    assert any("head_dim changed (4 -> 6)" in r for r in res.plan.reasons), res.plan.reasons


def test_entity_attention_example_pair(tmp_path):
    """models/entity_attn_old.onnx -> entity_attn_new.onnx (one more token feature, 3 heads instead of 2,
    a feed-forward layer twice as wide) through the CLI, then our own onnxruntime comparison."""
    import json
    from pathlib import Path

    import onnx
    models = Path(__file__).resolve().parent.parent / "models"
    out = tmp_path / "trained.onnx"
    run = forked_cli(models / "entity_attn_old.onnx", models / "entity_attn_new.onnx", "-o", out)
    assert run.returncode == 0, run.stderr
    assert "PRESERVED" in run.stdout
    old = onnx.load(str(models / "entity_attn_old.onnx"))
    meta = {p.key: p.value for p in onnx.load(str(models / "entity_attn_new.onnx")).metadata_props}
    old_units = json.loads({p.key: p.value for p in old.metadata_props}["onnx_surgery.units.obs"])
    new_units = json.loads(meta["onnx_surgery.units.obs"])
    rng = np.random.default_rng(0)
    x = rng.standard_normal((16, 4, len(old_units))).astype(np.float32)
    x[:, :, 1:5] = np.eye(4, dtype=np.float32)     # the one-hot token ids, as the policy saw them
    xn = np.zeros((16, 4, len(new_units)), dtype=np.float32)
    xn[..., :len(old_units)] = x
    from helpers import run as ort_run
    diff = np.abs(ort_run(old, {"obs": x})["q"] - ort_run(onnx.load(str(out)), {"obs": xn})["q"]).max()
    assert diff <= 1e-5, diff


def _heads_graph(tail_op: str, reshape_to, n=6, static_batch=None):
    """x [N, n] -> MatMul (a layer) -> Reshape(reshape_to) -> tail_op -> ... -> Gemm: hand-made graphs for bad input."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(0)
    batch = static_batch or "N"
    inits = [numpy_helper.from_array(rng.standard_normal((n, n)).astype(np.float32), "w"),
             numpy_helper.from_array(np.array(reshape_to, dtype=np.int64), "shape"),
             numpy_helper.from_array(np.array([-1, n], dtype=np.int64), "back"),
             numpy_helper.from_array(rng.standard_normal((2, n)).astype(np.float32), "head.w")]
    nodes = [helper.make_node("MatMul", ["x", "w"], ["p"], name="proj"),
             helper.make_node("Reshape", ["p", "shape"], ["h"], name="split_heads")]
    if tail_op == "Concat":
        nodes.append(helper.make_node("Concat", ["h", "h"], ["t"], name="odd_op", axis=0))
    else:
        nodes.append(helper.make_node(tail_op, ["h"], ["t"], name="odd_op"))
    nodes += [helper.make_node("Reshape", ["t", "back"], ["m"], name="merge"),
              helper.make_node("Gemm", ["m", "head.w"], ["q"], name="head", transB=1)]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [batch, n])],
                              [helper.make_tensor_value_info("q", TensorProto.FLOAT, None)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def test_unknown_op_on_heads_is_a_one_line_error():
    model = _heads_graph("Concat", [-1, 2, 3])
    with pytest.raises(onnx_surgery.SurgeryError) as exc:
        onnx_surgery.plan(model, model)
    text = str(exc.value)
    assert "Concat" in text and "odd_op" in text and "\n" not in text


def test_heads_that_do_not_divide_exit_2(tmp_path):

    import onnx
    model = _heads_graph("Identity", [3, 4], n=6, static_batch=2)   # 2 x 6 -> 3 x 4 cuts the 6 units
    onnx.save(model, tmp_path / "m.onnx")
    run = forked_cli(tmp_path / "m.onnx", tmp_path / "m.onnx", "--dry-run")
    assert run.returncode == 2, (run.stdout, run.stderr)
    assert "split_heads" in run.stderr and "does not divide" in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1 and "Traceback" not in run.stderr


def test_onnx_attention_op_opset23():
    """torch's dynamo exporter at opset 23 emits the ONNX Attention op: more heads through it."""
    import tempfile
    from pathlib import Path

    import onnx
    torch.manual_seed(10)
    models = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, m in enumerate((EntityAttention(d=8, heads=2), EntityAttention(d=12, heads=3))):
            path = Path(tmp) / f"m{i}.onnx"
            torch.onnx.export(m.eval(), (torch.randn(2, T, NF),), str(path), dynamo=True, opset_version=23,
                              input_names=["obs"], output_names=["q"],
                              dynamic_shapes=({0: torch.export.Dim("batch", min=1, max=64)},))
            models.append(onnx.load(str(path)))
    assert any(n.op_type == "Attention" for n in models[1].graph.node)
    res = onnx_surgery.surgery(*models)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.max_abs_diff <= 1e-5
    assert compare_shared(models[0], res.model, old_units=list("0123"), new_units=list("0123"), shape_rest=(T, NF)) <= 1e-5


def test_position_table_sliced_at_run_time():
    """The legacy exporter slices `pos.weight[:T]` with T read from the input's shape: the whole
    table is the layer, its first rows are copied, the longer table's new rows keep their init."""
    torch.manual_seed(11)
    res = _exact(Encoder(positions=T), Encoder(positions=T + 3), dynamo=False)
    pos = res.plan.new.layer_by_id["pos"]
    assert pos.kind == "table" and pos.attrs["rows"] == T + 3


def test_raw_cross_attention_export_says_how_to_export():
    """A raw export of cross-attention cuts the packed in_proj at run time: a one-line error, not a silent
    'new model's values'."""
    torch.manual_seed(12)
    model = torch_export(CrossAttention().eval(), (torch.randn(2, 3, 8), torch.randn(2, T, 8)), dynamo=True,
                         inputs=("query", "memory"), outputs=("out",))
    with pytest.raises(onnx_surgery.SurgeryError) as exc:
        onnx_surgery.plan(model, model)
    assert "converters.torch.export" in str(exc.value) and "\n" not in str(exc.value)


def test_head_grid_arithmetic():
    """heads.py on its own: a projection of 8 units cut into 2 heads of 4 merged into the batch axis
    ([T, B, 8] -> [T, B*2, 4]), moved, split out again ([B*2, T, 4] -> [B, 2, T, 4]) and merged back."""
    from onnx_surgery import heads
    from onnx_surgery.units import TU
    ids = [f"q:{k}" for k in range(8)]
    grid, pieces = heads.reshape_grid(TU(2, ids, 3), [5, 3, 8], [5, 6, 4])
    assert grid == [(1, 2, 1, False), (2, 4, 1, True)] and pieces == [[2, 4]]
    names = heads.split_names(ids, heads.grid_of(TU(2, ids, 3)), 0, [2, 4])
    assert names["q:5"] == "q:1.1"
    tu = heads.move_axes(heads.make_tu(grid, ids, 3), {0: 1, 1: 0, 2: 2}, 3)        # [B*2, T, 4]
    grid, _ = heads.reshape_grid(tu, [6, 5, 4], [3, 2, 5, 4])                      # [B, 2, T, 4]
    assert grid == [(1, 2, 1, True), (3, 4, 1, True)]
    back = heads.make_tu(grid, ids, 4)
    merged = heads.move_axes(back, {0: 1, 1: 2, 2: 0, 3: 3}, 4)                      # [T, B, 2, 4]
    grid, _ = heads.reshape_grid(merged, [5, 3, 2, 4], [15, 8])
    flat = heads.make_tu(grid, merged.ids, 2)
    assert flat.grid is None and flat.axis == 1 and flat.ids == ids               # the output projection's input
    with pytest.raises(onnx_surgery.SurgeryError):
        heads.reshape_grid(TU(1, ids[:6], 2), [2, 6], [3, 4])
