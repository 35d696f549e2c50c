"""Which old layer each new layer continues.

Evidence, strongest first:

  manual     ``--pair OLD=NEW`` (``pairs=`` in the API)
  id         both layers carry the same ``onnx_surgery.layer_id`` set by a user (annotate --layer)
  name       the same default name (exporter scope, weight name, or an id a converter wrote from the
             framework's layer name, tagged ``onnx_surgery.layer_id_from = name``)
  structure  the place of the layer in the graph: the graph inputs and outputs it depends on and
             feeds (ports pair by name, as the verification pairs them), whether it reads an input
             or writes an output directly, its kind and its sizes

Names are evidence, not law: an ``nn.Sequential`` renumbers its layers when one is inserted, so a
name can pair the old output layer with a new hidden one. In ``auto`` mode layers are grouped by
the ports they depend on and feed, and each group's old and new layer sequences (in graph order)
are aligned like a diff (Needleman-Wunsch): an inserted layer is a gap, a renamed one a match, and
a shared name is a bonus that a contradiction with the ports or sizes outweighs. Where two optimal
alignments pair a layer with two parallel, interchangeable layers, nothing tells them apart: stop
and say how to settle it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from . import contract
from . import ids as idmod
from .analyse import identity_is_exact, identity_possible
from .errors import SurgeryError
from .graph import GraphIndex
from .kinds import Layer
from .rules import ops_with

MODES = ("ids", "names", "auto")
HOW = ("manual", "id", "name", "structure")  # how a pair was made, strongest first

# ops whose outputs are shapes, not data: a path through them does not make a layer read a tensor
_SHAPE_OPS = ops_with("reads_shape") | ops_with("from_shape")

# Alignment scores: a match of the same kind, plus agreements (see _score). Sizes: equal, grown (a
# widening keeps every old unit) or shrunk (units dropped). A new layer left unpaired that cannot
# start as an identity costs _GAP, a shrunk size as much: of two readings of an edit, prefer the
# one that can preserve the old function (an inserted layer that is an identity, a layer that
# keeps its units) over two agreeing names.
_MATCH, _PORT, _NAME, _GAP, _FIXED = 4.0, 4.0, 3.0, 10.0, 1000.0
_EQUAL, _GROWN, _SHRUNK = 2.0, 1.0, -10.0


@dataclass
class Pair:
    old: str
    new: str
    how: str  # manual | id | name | structure
    why: str

    def as_dict(self):
        return {"old": self.old, "new": self.new, "paired_by": self.how, "why": self.why}


@dataclass
class Pairing:
    mode: str
    pairs: dict[str, Pair] = field(default_factory=dict)  # new layer id -> pair
    old_ids: set[str] = field(default_factory=set)
    unpaired: dict[str, str] = field(default_factory=dict)  # new layer id -> why no old layer fits

    def units_key(self, layer_id: str) -> str:
        """The name a new layer's hidden unit ids are made from: its partner's, so that the units of a
        pair are one set; an unpaired layer gets a name no old layer has."""
        p = self.pairs.get(layer_id)
        if p is not None:
            return p.old
        key = layer_id
        while key in self.old_ids:
            key += "'"
        return key


@dataclass
class _Info:
    """A layer's place in its graph."""

    layer: Layer
    idx: int
    explicit: bool  # a user-given onnx_surgery.layer_id (not a converter's copy of a name)
    label: str  # the weight or node name, for `annotate --layer`
    reads: frozenset = frozenset()  # shared graph inputs read with no layer in between
    writes: frozenset = frozenset()  # shared graph outputs written with no layer in between
    ins: frozenset = frozenset()  # shared graph inputs it depends on
    outs: frozenset = frozenset()  # shared graph outputs it feeds
    can_identity: bool = False  # could start as an exact identity if it were new
    preds: set = field(default_factory=set)
    anc: set = field(default_factory=set)

    @property
    def sig(self):
        return (self.ins, self.outs)

    def shape(self) -> str:
        a = self.layer.attrs
        return f"{self.layer.kind} {a.in_size}->{a.out_size}"

    def place(self) -> str:
        parts = [f"{verb} {_ports(ps)}" for verb, ps in (("reads", self.reads), ("writes", self.writes)) if ps]
        return " and ".join(parts) if parts else "hidden"


def exact_identity_possible(gi, layer) -> bool:
    """Could this layer, were it new, start as an identity that changes nothing where it stands?"""
    if not all(gi.node(k).output and gi.node(k).output[0] for k in layer.nodes):
        return False
    return identity_possible(gi, layer) and identity_is_exact(gi, layer)


def check_mode(mode: str) -> None:
    if mode not in MODES:
        raise SurgeryError(f"--pairing {mode!r}: choose ids, names or auto")


def structure(gi: GraphIndex, layers: list[Layer], canonical: dict[str, str], shared: set[str]) -> list[_Info]:
    """Each layer's ports and neighbours. `canonical` maps a port name of this graph to the name it
    pairs with; `shared` is the set of canonical port names present in both models."""
    layer_of = {k: i for i, layer in enumerate(layers) for k in layer.nodes}
    infos = []
    for i, layer in enumerate(layers):
        node = gi.node(layer.node)
        meta = idmod.props(node)
        explicit = contract.LAYER_ID in meta and meta.get(contract.LAYER_ID_FROM) != contract.FROM_NAME
        w = layer.slots.get("weight") or layer.slots.get("table") or layer.slots.get("scale")
        label = (w.tensor if w and w.tensor else node.name) or layer.id
        infos.append(_Info(layer, i, explicit, label, can_identity=exact_identity_possible(gi, layer)))

    def walk(start: list[str], own: int | None):
        """Layers and graph outputs reached from `start` without passing through another layer."""
        found, ports = gi.reach(start, layer_of, _SHAPE_OPS)
        found.discard(own)
        return found, ports

    def shared_name(name):
        c = canonical.get(name, name)
        return c if c in shared else None

    for name in gi.input_names:
        c = shared_name(name)
        for i in walk([name], None)[0] if c is not None else ():
            infos[i].reads |= {c}
    for i, layer in enumerate(layers):
        start = [o for k in layer.nodes for o in gi.node(k).output if o]
        found, ports = walk(start, i)
        infos[i].writes = frozenset(c for c in map(shared_name, ports) if c is not None)
        for j in found:
            infos[j].preds.add(i)
    # layers come in graph (topological) order: ancestors and port sets accumulate forward and back
    for info in infos:
        ins = set(info.reads)
        for p in info.preds:
            info.anc |= infos[p].anc | {p}
            ins |= infos[p].ins
        info.ins = frozenset(ins)
    for info in reversed(infos):  # every successor has added its outs to this layer's by now
        info.outs |= info.writes
        for p in info.preds:
            infos[p].outs |= info.outs
    return infos


def _recurrent_alt(layer_id: str) -> str:
    """The other name of a recurrent layer: `X.l0` for `X`, `X` for `X.l0` (see _same_name)."""
    return layer_id[:-3] if layer_id.endswith(".l0") else layer_id + ".l0"


def _same_name(a: str, b: str) -> bool:
    """Equal names, or a one-layer recurrent `X` and the first layer `X.l0` of a stacked one
    (converters name the layers of a multi-layer torch LSTM `lstm.l0`, `lstm.l1`)."""
    return a == b or a == b + ".l0" or b == a + ".l0"


def _compatible(o: Layer, n: Layer) -> bool:
    return o.kind == n.kind and o.kind_spec.pairable(o, n)


def _score(o: _Info, n: _Info) -> float | None:
    if o.sig != n.sig or not _compatible(o.layer, n.layer):
        return None
    a, b = o.layer.attrs, n.layer.attrs
    s = _MATCH
    for x, y in ((a.in_size, b.in_size), (a.out_size, b.out_size)):
        if x is not None and y is not None:
            s += _EQUAL if x == y else _GROWN if y > x else _SHRUNK
    s += _PORT * (o.reads == n.reads) + _PORT * (o.writes == n.writes)
    s += _NAME * _same_name(o.layer.id, n.layer.id)
    return s


def _align(olds: list[_Info], news: list[_Info], fixed: dict[int, int]) -> tuple[float, list[tuple[int, int]]]:
    """Needleman-Wunsch with free gaps: (best score, [(old, new) index pairs in the group])."""
    m, n = len(olds), len(news)
    fixed_new = set(fixed.values())
    sc: list[list[float | None]] = [[None] * n for _ in range(m)]
    for i, o in enumerate(olds):
        for j, nw in enumerate(news):
            if o.idx in fixed or nw.idx in fixed_new or o.explicit or nw.explicit:
                if fixed.get(o.idx) == nw.idx:
                    sc[i][j] = _FIXED
                continue
            sc[i][j] = _score(o, nw)
    gap = [0.0 if nw.can_identity else _GAP for nw in news]
    F = [[0.0] * (n + 1) for _ in range(m + 1)]
    for j in range(1, n + 1):
        F[0][j] = F[0][j - 1] - gap[j - 1]
    for i in range(1, m + 1):
        row, prev = F[i], F[i - 1]
        for j in range(1, n + 1):
            best = max(prev[j], row[j - 1] - gap[j - 1])
            s = sc[i - 1][j - 1]
            if s is not None and prev[j - 1] + s > best:
                best = prev[j - 1] + s
            row[j] = best
    pairs: list[tuple[int, int]] = []
    i, j = m, n
    while i > 0 and j > 0:
        s = sc[i - 1][j - 1]
        if s is not None and F[i][j] == F[i - 1][j - 1] + s:
            pairs.append((i - 1, j - 1))
            i, j = i - 1, j - 1
        elif F[i][j] == F[i - 1][j]:
            i -= 1
        else:
            j -= 1
    return F[m][n], pairs[::-1]


def pair_layers(
    old_infos: list[_Info], new_infos: list[_Info], *, mode: str = "auto", manual: dict[str, str] | None = None
) -> Pairing:
    """Pair the layers of two graphs (see the module docstring). manual: old id -> new id."""
    check_mode(mode)
    m = _Matching(mode, old_infos, new_infos)
    m.by_hand(manual or {})
    m.by_ids()
    if mode == "names":
        m.by_names()
    elif mode == "auto":
        m.by_structure()
        m.by_names_left()
    return m.finish()


class _Matching:
    """The pairs found so far, in the order pair_layers tries: --pair, ids, then names or structure."""

    def __init__(self, mode: str, old_infos: list[_Info], new_infos: list[_Info]) -> None:
        self.res = Pairing(mode, old_ids={i.layer.id for i in old_infos})
        self.old_infos, self.new_infos = old_infos, new_infos
        self.old_by = {i.layer.id: i for i in old_infos}
        self.new_by = {i.layer.id: i for i in new_infos}
        self.taken_old: dict[str, str] = {}  # old id -> new id

    def add(self, o: _Info, n: _Info, how: str, why: str) -> None:
        self.res.pairs[n.layer.id] = Pair(o.layer.id, n.layer.id, how, why)
        self.taken_old[o.layer.id] = n.layer.id

    def by_hand(self, manual: dict[str, str]) -> None:
        for old_id, new_id in manual.items():
            for side, lid, by in (("old", old_id, self.old_by), ("new", new_id, self.new_by)):
                if lid not in by:
                    raise SurgeryError(
                        f"--pair {old_id}={new_id}: the {side} model has no layer {lid!r} (its layers: {', '.join(by)})"
                    )
            if old_id in self.taken_old or new_id in self.res.pairs:
                raise SurgeryError(
                    f"--pair {old_id}={new_id}: {old_id if old_id in self.taken_old else new_id!r} "
                    "is already paired by another --pair"
                )
            self.add(self.old_by[old_id], self.new_by[new_id], "manual", f"--pair {old_id}={new_id}")

    def by_ids(self) -> None:
        """A user's id is law both ways: it pairs with the same id only, and never by name or structure."""
        for n in self.new_infos:
            o = self.old_by.get(n.layer.id)
            if o is None:  # the recurrent `X` <-> `X.l0` rule, for ids as for names
                alt = _recurrent_alt(n.layer.id)
                o = self.old_by.get(alt) if alt not in self.new_by else None
            if n.layer.id in self.res.pairs or o is None or o.layer.id in self.taken_old:
                continue
            if o.explicit or n.explicit:
                both = o.explicit and n.explicit
                where = (
                    "both models" if both else f"the {'old' if o.explicit else 'new'} model, the same name in the other"
                )
                self.add(o, n, "id", f"onnx_surgery.layer_id {n.layer.id!r} in {where}")

    def name_partners(self):
        """(old, new) for each new layer not paired yet whose name a free old layer has: looked up as the
        pairs are added (see _name_partner)."""
        for n in self.new_infos:
            o = None if n.layer.id in self.res.pairs else _name_partner(n, self.old_infos, self.taken_old, self.new_by)
            if o is not None:
                yield o, n

    def by_names(self) -> None:
        for o, n in self.name_partners():
            same = o.layer.id == n.layer.id
            why = f"same name {o.layer.id!r}" if same else f"recurrent {o.layer.id!r} continues as {n.layer.id!r}"
            self.add(o, n, "name", why)

    def by_structure(self) -> None:
        """Align each group of layers with the same ports; names and fixed pairs count in the score."""
        res, taken_old = self.res, self.taken_old
        fixed = {self.old_by[p.old].idx: self.new_by[p.new].idx for p in res.pairs.values()}
        groups: dict[tuple, tuple[list[_Info], list[_Info]]] = {}
        for o in self.old_infos:
            groups.setdefault(o.sig, ([], []))[0].append(o)
        for n in self.new_infos:
            groups.setdefault(n.sig, ([], []))[1].append(n)
        for olds, news in groups.values():
            if not olds or not news:
                continue
            free_o = [o for o in olds if o.layer.id not in taken_old]
            free_n = [n for n in news if n.layer.id not in res.pairs]
            if not free_o or not free_n:
                continue
            if _names_agree(free_o, free_n):
                for o, n in zip(free_o, free_n):
                    self.add(o, n, "name", _name_why(o, n))
                continue
            _, pairs = _align(olds, news, fixed)
            for i, j in pairs:
                o, n = olds[i], news[j]
                if n.layer.id in res.pairs or o.layer.id in taken_old:
                    continue
                if _same_name(o.layer.id, n.layer.id):
                    self.add(o, n, "name", _name_why(o, n))
                    continue
                self.add(o, n, "structure", _structure_why(o, n, self.old_by, self.new_by))
        _check_parallel(res, self.old_infos, self.new_infos, self.old_by, self.new_by)
        taken_old.clear()
        taken_old.update({p.old: p.new for p in res.pairs.values()})

    def by_names_left(self) -> None:
        """Names the structure could not place (their ports differ) still pair, and say so."""
        for o, n in self.name_partners():
            why = f"same name {o.layer.id!r}; the structure does not place it"
            if o.sig != n.sig:
                why += (
                    f" (old: depends on {_ports(o.ins)}, feeds {_ports(o.outs)}; new: depends on {_ports(n.ins)}, "
                    f"feeds {_ports(n.outs)})"
                )
            elif _score(o, n) is not None:
                why += f" ({o.shape()} -> {n.shape()})"
            self.add(o, n, "name", why)

    def finish(self) -> Pairing:
        why = {"ids": "no old layer carries the same onnx_surgery.layer_id", "names": "no old layer has this name"}
        for n in self.new_infos:
            if n.layer.id not in self.res.pairs:
                self.res.unpaired[n.layer.id] = why.get(
                    self.res.mode, "no unpaired old layer of its kind fits its place in the graph"
                )
        return self.res


def _ports(ps) -> str:
    return ", ".join(repr(p) for p in sorted(ps)) or "no shared port"


def _name_partner(n: _Info, old_infos, taken_old, new_by) -> _Info | None:
    if n.explicit:
        return None
    free = (o for o in old_infos if o.layer.id not in taken_old and not o.explicit)
    return next((o for o in free if _compatible_name(o, n, new_by)), None)


def _compatible_name(o: _Info, n: _Info, new_by) -> bool:
    if o.layer.id == n.layer.id:
        return True
    alt = _recurrent_alt(n.layer.id)
    return o.layer.id == alt and alt not in new_by


def _names_agree(olds: list[_Info], news: list[_Info]) -> bool:
    """The quick path: the same names in the same order, each pair of one kind with the same ports."""
    return len(olds) == len(news) and all(
        o.layer.id == n.layer.id
        and not o.explicit
        and not n.explicit
        and _compatible(o.layer, n.layer)
        and o.reads == n.reads
        and o.writes == n.writes
        for o, n in zip(olds, news)
    )


def _name_why(o: _Info, n: _Info) -> str:
    return f"same name {o.layer.id!r}; kind and place agree ({n.place()})"


def _structure_why(o: _Info, n: _Info, old_by, new_by) -> str:
    why = f"same place in the graph: {n.shape()} ({o.shape()} in the old model), {n.place()}"
    same = new_by.get(o.layer.id)
    if same is not None and same is not n:
        why += f"; the new layer named {o.layer.id!r} is {same.shape()}, {same.place()}, so the name does not pair them"
    return why


def _check_parallel(res: Pairing, old_infos, new_infos, old_by, new_by) -> None:
    """Parallel layers (neither feeds the other) have no order, so the alignment's graph order
    between them means nothing: swap a structural pair with a parallel one where the swap scores
    better (names decide), and refuse where it scores the same (nothing tells them apart)."""
    for _ in range(4 * len(new_infos) + 1):
        if not _swap_once(res, old_infos, new_infos, old_by, new_by):
            break
    partner_of_old = {p.old: p.new for p in res.pairs.values()}
    for p in list(res.pairs.values()):
        if p.how != "structure":
            continue
        o, n = old_by[p.old], new_by[p.new]
        here = _pair_score(o, n)
        for n2, o2 in _rivals(res, n, new_infos, old_by):
            s1 = _score(o, n2)
            if s1 is None:
                continue
            if not _parallel(n, n2):
                if o2 is None and s1 >= here:  # a tie along one path: say so
                    p.why += f"; new layer {n2.layer.id!r} ({n2.shape()}) fits as well and is the one left new"
                continue
            if o2 is None and s1 >= here or o2 is not None and _gain(o, n, o2, n2) >= 0:
                raise _ambiguous(f"old layer {o.layer.id!r} ({o.shape()}) fits new layers", o, n, o, n2, n.label)
        for o2 in old_infos:
            if o2 is o or o2.sig != o.sig or not _parallel(o, o2) or o2.layer.id in partner_of_old:
                continue
            s2 = _score(o2, n)
            if s2 is not None and s2 >= here:
                raise _ambiguous(f"new layer {n.layer.id!r} ({n.shape()}) fits old layers", o, n, o2, n, n.label)


def _rivals(res: Pairing, n: _Info, new_infos, old_by):
    """The other new layers of n's ports that a pair made by hand or by id does not hold, each with
    the old layer paired with it (None: unpaired)."""
    for n2 in new_infos:
        q = res.pairs.get(n2.layer.id)
        if n2 is not n and n2.sig == n.sig and (q is None or q.how not in ("manual", "id")):
            yield n2, old_by[q.old] if q is not None else None


def _ambiguous(fits: str, o: _Info, n: _Info, o2: _Info, n2: _Info, label: str) -> SurgeryError:
    """Two pairs fit one layer equally: o-n and o2-n2 (one side the same layer)."""
    a, b = (n, n2) if o is o2 else (o, o2)
    return SurgeryError(
        f"ambiguous pairing: {fits} {a.layer.id!r} and {b.layer.id!r} equally (parallel, same kind, sizes and "
        f"ports; nothing tells them apart); settle it with --pair {o.layer.id}={n.layer.id} or --pair "
        f"{o2.layer.id}={n2.layer.id}, or give both models the same ids with onnx-surgery annotate NEW "
        f"--layer {label}={o.layer.id}"
    )


def _gain(o, n, o2, n2) -> float:
    """How much better o-n2 and o2-n score than o-n and o2-n2 (None scores: no swap)."""
    s1, s2, s0, s3 = _score(o, n2), _score(o2, n), _score(o, n), _score(o2, n2)
    if s1 is None or s2 is None or s0 is None or s3 is None:  # a pair made by name may have no score
        return float("-inf")
    return s1 + s2 - s0 - s3


def _pair_score(o: _Info, n: _Info) -> float:
    """The score of a structural pair: never None, as _align and _repair pair only where _score is not."""
    s = _score(o, n)
    assert s is not None
    return s


def _swap_once(res: Pairing, old_infos, new_infos, old_by, new_by) -> bool:
    """One improving swap of a structural pair with a parallel pair (or an unpaired parallel layer)."""
    taken = {p.old for p in res.pairs.values()}
    for p in list(res.pairs.values()):
        if p.how != "structure":
            continue
        o, n = old_by[p.old], new_by[p.new]
        for n2, o2 in _rivals(res, n, new_infos, old_by):
            if not _parallel(n, n2):
                continue
            better = (_score(o, n2) or float("-inf")) > _pair_score(o, n) if o2 is None else _gain(o, n, o2, n2) > 0
            if better:
                del res.pairs[n.layer.id]
                res.pairs.pop(n2.layer.id, None)
                _repair(res, o, n2, old_by, new_by)
                if o2 is not None:
                    _repair(res, o2, n, old_by, new_by)
                return True
        for o2 in old_infos:
            if o2 is o or o2.sig != o.sig or not _parallel(o, o2) or o2.layer.id in taken or o2.explicit:
                continue
            if (_score(o2, n) or float("-inf")) > _pair_score(o, n):
                del res.pairs[n.layer.id]
                _repair(res, o2, n, old_by, new_by)
                return True
    return False


def _repair(res: Pairing, o: _Info, n: _Info, old_by, new_by) -> None:
    how, why = (
        ("name", _name_why(o, n))
        if _same_name(o.layer.id, n.layer.id)
        else ("structure", _structure_why(o, n, old_by, new_by) + "; parallel layers, paired by the better fit")
    )
    res.pairs[n.layer.id] = Pair(o.layer.id, n.layer.id, how, why)


def _parallel(a: _Info, b: _Info) -> bool:
    return a.idx != b.idx and a.idx not in b.anc and b.idx not in a.anc


def pair_graphs(
    old_gi: GraphIndex,
    old_layers: list[Layer],
    new_gi: GraphIndex,
    new_layers: list[Layer],
    rename: dict[str, str],
    *,
    mode: str = "auto",
    manual: dict[str, str] | None = None,
) -> Pairing:
    """Pair two graphs' layers; `rename` maps the new model's port names to the old model's."""
    old_ports = set(old_gi.input_names) | set(old_gi.output_names)
    new_canon = {p: rename.get(p, p) for p in list(new_gi.input_names) + list(new_gi.output_names)}
    shared = old_ports & set(new_canon.values())
    old_infos = structure(old_gi, old_layers, {}, shared)
    new_infos = structure(new_gi, new_layers, new_canon, shared)
    return pair_layers(old_infos, new_infos, mode=mode, manual=manual)
