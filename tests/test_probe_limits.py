"""The shape probe at real sizes (issue 21 point 2): large float weights are zeros computed in the
probe instead of copies, the shapes it learns are those of the model itself, and its size limit comes
from the memory available (a fixed 512 MiB refused GPT-2 small)."""
from __future__ import annotations

from pathlib import Path

import onnx
import pytest
from fuzz_options import legacy_attention_file

import onnx_surgery
from onnx_surgery import shapes
from onnx_surgery.graph import GraphIndex

T = 4


@pytest.fixture(scope="module")
def legacy_attention(tmp_path_factory):
    """nn.MultiheadAttention under torch's legacy exporter, wide enough that its weights are stood in
    for: its head split needs the probe's shapes."""
    return Path(legacy_attention_file(tmp_path_factory.mktemp("probe"), 128, 4, T))


def test_large_weights_are_zeros_computed_in_the_probe(legacy_attention):
    gi = GraphIndex(onnx.load(legacy_attention))
    model, size = shapes.probe_model(gi)
    stood_in = {n.output[0] for n in model.graph.node if n.op_type == "ConstantOfShape"}
    large = {t.name for t in gi.model.graph.initializer if onnx.numpy_helper.to_array(t).nbytes >= shapes.STAND_IN_BYTES}
    assert large and stood_in == large
    assert size < sum(t.ByteSize() for t in gi.model.graph.initializer) // 2
    full = shapes.RuntimeShapes(gi)
    full._shapes = None
    learned = full._run()
    assert full.error is None and learned
    # the same shapes as a run with the real weights
    m = onnx.load(legacy_attention)
    for n in m.graph.node:
        for o in n.output:
            if o not in {x.name for x in m.graph.output}:
                m.graph.output.append(onnx.helper.make_empty_tensor_value_info(o))
    real, error = shapes.probe(m.SerializeToString())
    assert error is None
    assert {k: v for k, v in learned.items() if k in real} == {k: real[k] for k in learned if k in real}


def test_the_limit_comes_from_the_memory_available(legacy_attention, monkeypatch):
    assert shapes.MAX_RUN_BYTES is None  # by default: a share of what the machine has free now
    onnx_surgery.plan(legacy_attention, legacy_attention)
    monkeypatch.setattr(shapes, "MAX_RUN_BYTES", 16)
    with pytest.raises(onnx_surgery.SurgeryError) as exc:
        onnx_surgery.plan(legacy_attention, legacy_attention)
    assert "too large to run for its shapes" in str(exc.value) and "GiB allowed" in str(exc.value)
