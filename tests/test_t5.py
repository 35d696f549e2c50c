"""T5 (issue 21 point 1): the encoder's and the decoder's embedding read one tied table, which the
converter gives one layer id ('m.shared'); the second use gets 'm.shared#2' and the table is planned
consistently for both. Tiny configuration, legacy exporter (dynamo fails inside torch on T5's
attention reshape); our own onnxruntime run compares old against result. Also: no walk back up the
graph crashes on a node without inputs (verify's vocabulary walk reached a Constant)."""
from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import transformers as T
from onnx import TensorProto, helper

import onnx_surgery
from onnx_surgery.converters import torch as ct

VOCAB = 64


class Seq2Seq(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.m = model

    def forward(self, ids: torch.Tensor, dec: torch.Tensor) -> torch.Tensor:
        return self.m(input_ids=ids, decoder_input_ids=dec, use_cache=False).logits


def t5(seed: int, **changes) -> torch.nn.Module:
    cfg = dict(vocab_size=VOCAB, d_model=16, d_kv=8, d_ff=32, num_layers=1, num_decoder_layers=1, num_heads=2,
               relative_attention_num_buckets=8, decoder_start_token_id=0)
    cfg.update(changes)
    torch.manual_seed(seed)
    return Seq2Seq(T.T5ForConditionalGeneration(T.T5Config(**cfg))).eval()


def feeds(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"ids": rng.integers(0, VOCAB, (2, 6)), "dec": rng.integers(0, VOCAB, (2, 5))}


@pytest.mark.parametrize("changes", [dict(vocab_size=VOCAB + 10), dict(d_ff=48)], ids=["tokens", "wider-ffn"])
def test_t5_tied_table_of_two_embeddings(tmp_path, changes):
    x = tuple(torch.from_numpy(v) for v in feeds(0).values())
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    for name, seed, kw in (("old", 0, {}), ("new", 1, changes)):
        ct.export(t5(seed, **kw), x, paths[name], input_names=["ids", "dec"], output_names=["logits"], dynamo=False)
    result = onnx_surgery.surgery(paths["old"], paths["new"], progress=False, atol=1e-4, rtol=1e-4)
    result.save(paths["result"])
    ids = {lp.id: lp.status for lp in result.plan.layers if lp.kind == "embedding"}
    assert ids["m.shared"] == ids["m.shared#2"] == "transferred"
    assert result.plan.expected_preserved and result.verification.preserved
    probe = feeds(5)
    a = ort.InferenceSession(paths["old"]).run(None, probe)[0]
    b = ort.InferenceSession(paths["result"]).run(None, probe)[0]
    assert float(np.abs(a - b[..., :VOCAB]).max()) <= 1e-5


def test_a_walk_up_the_graph_stops_at_a_node_without_inputs():
    """An embedding whose indices come from a Constant: the verification's walk to the graph input stops."""
    table = helper.make_tensor("emb", TensorProto.FLOAT, [5, 3], np.arange(15, dtype=np.float32))
    nodes = [
        helper.make_node("Constant", [], ["k"], value=helper.make_tensor("v", TensorProto.INT64, [2], [1, 3])),
        helper.make_node("Add", ["k", "ids"], ["i"]),  # the Constant first: the walk goes there
        helper.make_node("Gather", ["emb", "i"], ["y"], name="/emb/Gather"),
    ]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("ids", TensorProto.INT64, ["N", 2])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 2, 3])], [table])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    from onnx_surgery.graph import GraphIndex

    gi = GraphIndex(model)
    assert gi.first_input("k") is None and gi.first_input("i") == "k" and gi.first_input("ids") is None
    result = onnx_surgery.surgery(model, model, progress=False)
    assert result.verification.preserved
