"""Issue 26: converters keep library noise away from the user; a tracked report is rewritten
only when its content (its time stamp aside) changed."""
from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from experiments.report import STAMP_PREFIX, write_unless_only_stamp_changed
from onnx_surgery.converters.quiet import (
    TORCH_REGISTRATION_LOGGER,
    DropTorchvisionNotice,
    quiet_torch_exporter,
    without_tf_info,
)

TF_LINES = (b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR\n"
            b"I0000 00:00:1797517596.255041   11920 cpu_feature_guard.cc:227] This TensorFlow binary is optimized\n"
            b"To enable the following instructions: AVX2 FMA, in other operations, rebuild TensorFlow.\n"
            b"I0000 00:00:1797517604.822114   11920 single_machine.cc:377] Starting new session\n")


def test_tensorflow_info_lines_are_dropped_and_nothing_else():
    kept = b"W0000 00:00:1797517604.8 11920 op.cc:1] a real warning\nUserWarning: keep me\n"
    assert without_tf_info(TF_LINES + kept + TF_LINES) == kept


def test_torchvision_notice_is_dropped_once_installed():
    quiet_torch_exporter()
    quiet_torch_exporter()
    logger = logging.getLogger(TORCH_REGISTRATION_LOGGER)
    assert sum(isinstance(f, DropTorchvisionNotice) for f in logger.filters) == 1
    notice = logging.LogRecord(logger.name, logging.WARNING, "", 0, "torchvision is not installed. Skipping %s",
                               ("torchvision::nms",), None)
    other = logging.LogRecord(logger.name, logging.WARNING, "", 0, "something else", (), None)
    assert not logger.filter(notice) and logger.filter(other)


def test_native_stderr_is_filtered_around_a_block(tmp_path):
    # A child process: the block writes to file descriptor 2 as TensorFlow's C++ runtime does.
    code = textwrap.dedent(f"""
        import os, sys
        from onnx_surgery.converters.quiet import tf_info_silenced
        with tf_info_silenced():
            os.write(2, {TF_LINES!r})
            os.write(2, b"a real error\\n")
        print("done", file=sys.stderr)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    r = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr == b"a real error\ndone\n"


def test_report_with_only_a_new_time_stamp_is_left_alone(tmp_path):
    path = tmp_path / "RESULTS.md"
    body = "# Results\n\nrow 1\n"
    assert write_unless_only_stamp_changed(path, body + f"{STAMP_PREFIX}2026-01-01 10:00.\n")
    before = path.read_text()
    assert not write_unless_only_stamp_changed(path, body + f"{STAMP_PREFIX}2026-12-17 15:00.\n")
    assert path.read_text() == before
    assert write_unless_only_stamp_changed(path, body + "row 2\n" + f"{STAMP_PREFIX}2026-12-17 15:00.\n")
    assert "row 2" in path.read_text() and "15:00" in path.read_text()


def test_quiet_prints_nothing_at_all(tmp_path):
    models = Path(__file__).resolve().parent.parent / "models"
    for flag in ("-q", "--quiet"):
        out = tmp_path / f"o{flag}.onnx"
        r = subprocess.run([sys.executable, "-m", "onnx_surgery", str(models / "cartpole_obs2.onnx"),
                            str(models / "cartpole_obs4.onnx"), "-o", str(out), flag],
                           check=False, capture_output=True, text=True, timeout=300)
        assert (r.returncode, r.stdout, r.stderr) == (0, "", "") and out.exists()
