"""The onnxscript optimizer as the torch converter runs it on a dynamo export: without BatchNorm
folding and optional-bias removal (BatchNormalization stays a node), and with a parameter read
through an index left unfolded (its folded values would be a constant no parameter maps to)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def keep_batchnorm() -> Iterator[None]:
    """Run the onnxscript optimizer without BN folding and optional-bias removal.

    BatchNormalization stays a node, so a surgery finds it as a norm layer with its own
    parameters, and a Conv keeps its bias input even where the bias is zero.

    Returns:
        A context manager; onnxscript's default rewrite rules are restored on exit.

    Examples:
        >>> with keep_batchnorm():
        ...     program.optimize()  # a torch.onnx.ONNXProgram from the dynamo exporter
    """
    try:
        import onnxscript.rewriter as rw
        from onnxscript.rewriter.rules.common import _fuse_batchnorm, _remove_optional_bias
    except Exception:  # pragma: no cover - other onnxscript layouts
        yield
        return
    saved = rw._DEFAULT_REWRITE_RULES
    drop = set(_fuse_batchnorm.rules.rules) | set(_remove_optional_bias.rules.rules)
    rw._DEFAULT_REWRITE_RULES = tuple(r for r in saved if r not in drop)
    try:
        yield
    finally:
        rw._DEFAULT_REWRITE_RULES = saved


def optimize_unfolded_tables(prog: Any) -> None:
    """onnxscript's optimizer, except that a parameter read through an index (Swin's and MaxViT's relative
    position bias table) stays a Gather: folded, the gathered values are a constant no parameter maps to.

    Args:
        prog: a ``torch.onnx.ONNXProgram``; its model is optimised in place.

    Returns:
        None.

    Examples:
        >>> optimize_unfolded_tables(program)  # program = torch.onnx.export(..., dynamo=True)
    """
    try:
        from onnxscript.optimizer import optimize_ir
    except ImportError:  # pragma: no cover - other onnxscript layouts
        prog.optimize()
        return

    def should_fold(node: Any) -> bool | None:
        data = node.inputs[0] if node.op_type.startswith("Gather") and node.inputs else None
        if data is not None and data.is_initializer() and data.dtype is not None and data.dtype.is_floating_point():
            return False
        return None

    optimize_ir(prog.model, should_fold=should_fold)


def optimize(prog: Any) -> None:
    """Optimise a torch ONNXProgram in place, as the module docstring says.

    Args:
        prog: a ``torch.onnx.ONNXProgram`` from the dynamo exporter.

    Returns:
        None.

    Examples:
        >>> program = torch.onnx.export(net, (x,), dynamo=True, optimize=False)
        >>> optimize(program)  # what converters.torch.export runs before saving
    """
    with keep_batchnorm():
        optimize_unfolded_tables(prog)
