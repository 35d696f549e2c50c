"""Layer kinds, one file each, registered here in one place.

For an op several kinds look at, the order below is the order they are asked in
(an Add is a position table before it is a norm's bias). A new kind is a file
with a `LayerKind` subclass and one `register` line (or a `register` call from
outside, as tests/test_kinds.py does).
"""

from __future__ import annotations

from .base import (
    Layer,
    LayerAttrs,
    LayerKind,
    Slot,
    all_kinds,
    kind_of,
    kinds_for_op,
    register,
    unregister,
)
from .conv import Conv
from .dense import Dense
from .embedding import Embedding
from .free import FreeParameter
from .norm import INSTANCE_NORM, BatchNorm, LayerNorm
from .recurrent import GRU, LSTM, RNN
from .relpos import RelativePositionBias
from .scale import Scale
from .table import Table

register(Dense())
register(Conv(transpose=False))
register(Conv(transpose=True))
register(LSTM)
register(GRU)
register(RNN)
register(BatchNorm())
register(INSTANCE_NORM)
register(LayerNorm())
register(Embedding())
register(Table())
register(RelativePositionBias())
register(Scale())
register(FreeParameter())  # a fallback: asked after every other kind

__all__ = ["Layer", "LayerAttrs", "LayerKind", "Slot", "all_kinds", "kind_of", "kinds_for_op", "register", "unregister"]
