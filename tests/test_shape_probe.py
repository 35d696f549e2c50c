"""The shape probe (onnx_surgery/shapes.py) runs onnxruntime in a child process: a native abort there
is a one-line error of the command, not the end of it."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import onnx
import pytest
from fuzz_options import legacy_attention_file

import onnx_surgery
from onnx_surgery import shape_probe, shapes

T = 4


@pytest.fixture(scope="module")
def legacy_attention(tmp_path_factory) -> Path:
    """nn.MultiheadAttention under torch's legacy exporter: its head split needs the probe's shapes."""
    return Path(legacy_attention_file(tmp_path_factory.mktemp("probe"), 8, 2, T))


def test_probe_answers_as_an_in_process_run(legacy_attention):
    m = onnx.load(legacy_attention)
    for n in m.graph.node:
        for o in n.output:
            m.graph.output.append(onnx.helper.make_empty_tensor_value_info(o))
    data = m.SerializeToString()
    got, error = shapes.probe(data)
    assert error is None
    here = shape_probe.run(data, list(shapes.SAMPLES))
    assert got == {n: tuple(s) for n, s in zip(here["names"], here["shapes"])}
    assert shapes.run_spawned(data)[0] == 0   # the other platforms' way, a script, answers too


def test_a_native_abort_in_the_probe_is_a_one_line_error(legacy_attention, monkeypatch):
    import os
    monkeypatch.setattr(shape_probe, "run", lambda model, samples: os.abort())
    monkeypatch.setattr(shapes, "FORK_UNSAFE", ())  # the fork, whose child runs the patched probe (jax may be loaded here)
    with pytest.raises(onnx_surgery.SurgeryError) as exc:
        onnx_surgery.plan(legacy_attention, legacy_attention)
    assert "onnxruntime stopped while running the model for its shapes (signal 6)" in str(exc.value)
    assert "\n" not in str(exc.value)


def test_the_command_survives_an_abort_in_the_probe(legacy_attention, tmp_path):
    code = ("import os, sys; from onnx_surgery import shape_probe, cli; "
            "shape_probe.run = lambda model, samples: os.abort(); sys.exit(cli.main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", code, str(legacy_attention), str(legacy_attention), "-o",
                        str(tmp_path / "out.onnx"), "--no-verify"], capture_output=True, text=True, check=False)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "signal 6" in lines[0] and not (tmp_path / "out.onnx").exists()


def test_with_jax_loaded_the_probe_starts_an_interpreter_instead_of_forking(legacy_attention, tmp_path):
    """JAX's threads make a fork of the process unsafe (JAX warns that the child may deadlock): a Flax
    user's process that plans a model needing the probe neither forks nor sees that warning."""
    code = ("import os, sys, warnings; warnings.simplefilter('error'); import jax; "
            "from onnx_surgery import cli; os.fork = None; sys.exit(cli.main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", code, str(legacy_attention), str(legacy_attention), "-o",
                        str(tmp_path / "out.onnx"), "--quiet"], capture_output=True, text=True, check=False)
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "fork" not in r.stderr and (tmp_path / "out.onnx").exists()
