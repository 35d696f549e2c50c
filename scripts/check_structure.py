"""Check the repository's structure (issue 20, points 7 and 9); exit 1 on any violation.

    python scripts/check_structure.py            # the repository this script is in
    python scripts/check_structure.py --root DIR # another tree laid out the same way

It reports, for onnx_surgery/, converters/, experiments/, benchmarks/, scripts/ and tests/:

- circle:   every import circle (a strongly connected set of modules), counting module-level
            and in-function imports alike: a lazy import that only hides a circle is still one;
- climb:    every core import that points up the layer order (LAYERS below, from DESIGN.md's
            layout: io/contract/errors at the bottom, cli at the top), and every core module
            the order does not place;
- private:  every private name (``_x``) imported from another module, or read as an attribute
            of an imported module (``mod._x``); a package's private submodule imported by the
            package's own modules is not one;
- size:     in the core, every file over 600 lines, class over 250, function over 80, and the
            core's total code lines (no blank, comment-only or docstring line) above its budget
            (CORE_LINE_BUDGET, the goal) and above its ceiling (CORE_LINE_CEILING, a ratchet).

Imports are read with ``ast`` (nothing is imported); only imports that resolve to a file of the
tree count.  A directory without ``__init__.py`` holds scripts: they import their siblings by
bare name (their directory is on ``sys.path``), as do the test helpers under tests/.  Modules are
named by their folder (``converters.sb3``); an import of a package the build maps onto another
folder (``onnx_surgery.converters.sb3``, PACKAGE_DIRS) counts as one of that folder's modules.
"""
from __future__ import annotations

import argparse
import ast
import io
import sys
import tokenize
from dataclasses import dataclass, field
from pathlib import Path

CORE = "onnx_surgery"
SCANNED = ("onnx_surgery", "converters", "experiments", "benchmarks", "scripts", "tests")
# directories on sys.path when the files under a prefix run (tests: pytest's `pythonpath`)
EXTRA_PATHS = {"tests": ("tests", "tests/hostile")}
# pyproject.toml's package-dir: import name -> the folder that holds its code. The checkout's
# stand-in for a mapping (onnx_surgery/converters/__init__.py) is not installed and not scanned.
PACKAGE_DIRS = {"onnx_surgery.converters": "converters"}
STAND_INS = tuple(f"{name.replace('.', '/')}/__init__.py" for name in PACKAGE_DIRS)

# the core's layer order, bottom first: a module may import its own layer and those below.
# A name is a module or subpackage directly under onnx_surgery/ (a subpackage's files share
# its layer).  Modules that are being moved by issue 20 sit where their new home does.
# init holds pure initialisers (numpy only) that kinds/ start new layers with; clone plans copies
# (the planner calls it, nothing after planning does), as is kept (the initializers no layer holds); tensorplan/plan_value/plan_text are the plan
# value the planner emits; perturb re-runs verification on the result, so it sits above verify;
# options (checks of option values, errors only) is used from the API down; shape_probe is the
# child-process half of shapes.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("io", "contract", "errors", "options", "progress", "attributes", "units", "init"),
    ("graph", "ids"),
    ("normalise",),
    ("rules", "kinds", "propagate", "layers", "shapes", "shape_probe", "heads"),
    ("analyse",),
    ("pairing",),
    ("tensorplan", "plan_text"),
    ("plan_value",),
    ("clone", "kept"),
    ("planner",),
    ("apply", "remapped", "unchanged", "remap"),
    ("cuts", "verify_blocks"),
    ("verify",),
    ("perturb",),
    ("report", "picture"),
    ("api",),
    ("cli", "__main__", "__init__"),
)
MAX_FILE, MAX_CLASS, MAX_FUNCTION = 600, 250, 80
# the core's size before the redesign of issue 20 ("the core no larger than today"), in code lines
# (code_lines below: no blank, comment-only or docstring line), so that formatting and comments
# neither cost nor win anything: onnx_surgery/ at commit 1970e3a^, formatted with this repository's
# ruff config (pyproject.toml), counts 6,678.
CORE_LINE_BUDGET = 6678
# the ratchet on the way there: the core's code lines after issue 20 point 9's second pass (8,442), plus the
# rules issue 21 added after it (strided views, relative position tables, grouped convs, the dueling broadcast,
# split heads: 159 lines), then 8,603 less the third pass (94 lines merged outside rules/, kinds/ and normalise/):
# 8,509; +1 for verify's sessions without the memory arena; +257 for this round's issue-21 rules (Einsum 79,
# Slice bounds 31, packed halves 8, Tile 7, relative position tables 80, Pad 45; 7 more where they met the third
# pass in planner and propagate). A refactoring lowers it; it moves
# up only in a commit that names the feature that needed the lines, so the core never grows by accident.
CORE_LINE_CEILING = 8767


@dataclass
class Module:
    name: str            # dotted for package modules ("converters.sb3"), else the path ("benchmarks/run")
    path: Path           # relative to the root
    package: str | None  # the package a package module belongs to ("converters"), None for a script
    tree: ast.Module = field(repr=False)


@dataclass
class Edge:
    source: str
    target: str
    line: int
    names: tuple[str, ...] = ()   # what `from target import ...` took


@dataclass
class Findings:
    circles: list[str] = field(default_factory=list)
    climbs: list[str] = field(default_factory=list)
    private: list[str] = field(default_factory=list)
    sizes: list[str] = field(default_factory=list)
    core_lines: int = 0

    def kinds(self) -> dict[str, list[str]]:
        return {"circle": self.circles, "climb": self.climbs, "private": self.private, "size": self.sizes}


# -- reading the tree ----------------------------------------------------------------------------

def in_package(path: Path, root: Path) -> bool:
    return (root / path.parent / "__init__.py").exists()


def module_name(path: Path, root: Path) -> tuple[str, str | None]:
    """The name a file is imported by, and its package (None for a script)."""
    if not in_package(path, root):
        return path.with_suffix("").as_posix(), None
    parts = list(path.with_suffix("").parts)
    # the package root is the highest directory above which every directory has an __init__.py
    k = len(parts) - 1
    while k > 1 and (root / Path(*parts[:k - 1]) / "__init__.py").exists():
        k -= 1
    dotted = parts[k - 1:]
    if dotted[-1] == "__init__":
        dotted = dotted[:-1]
        return ".".join(dotted), ".".join(dotted)
    return ".".join(dotted), ".".join(dotted[:-1])


def read_modules(root: Path) -> dict[str, Module]:
    modules: dict[str, Module] = {}
    for top in SCANNED:
        for file in sorted((root / top).rglob("*.py")) if (root / top).is_dir() else ():
            rel = file.relative_to(root)
            if any(part.startswith(".") or part == "__pycache__" for part in rel.parts) or rel.as_posix() in STAND_INS:
                continue
            name, package = module_name(rel, root)
            try:
                tree = ast.parse(file.read_text(encoding="utf-8"), filename=str(rel))
            except SyntaxError as exc:
                print(f"check_structure: cannot parse {rel}: {exc}", file=sys.stderr)
                continue
            modules[name] = Module(name, rel, package, tree)
    return modules


class Resolver:
    """Turns an import statement of one module into the modules of the tree it names."""

    def __init__(self, modules: dict[str, Module]) -> None:
        self.modules = modules
        self.by_path = {m.path.with_suffix("").as_posix(): m.name for m in modules.values()}

    def _script(self, mod: Module, dotted: str) -> str | None:
        """A bare import of a script's sibling (or of a file on its extra paths)."""
        dirs = [mod.path.parent.as_posix()]
        for prefix, extra in EXTRA_PATHS.items():
            if mod.path.parts[0] == prefix:
                dirs += list(extra)
        for d in dirs:
            key = f"{d}/{dotted.replace('.', '/')}"
            for candidate in (key, key + "/__init__"):
                if candidate in self.by_path:
                    return self.by_path[candidate]
        return None

    def absolute(self, mod: Module, dotted: str) -> str | None:
        for name, folder in PACKAGE_DIRS.items():
            if dotted == name or dotted.startswith(name + "."):
                dotted = folder + dotted[len(name):]
        if dotted in self.modules:
            return dotted
        # a script's directory is on sys.path; a package module's is not (no implicit relative imports)
        return self._script(mod, dotted) if mod.package is None else None

    def relative(self, mod: Module, level: int, dotted: str | None) -> str | None:
        if mod.package is None:
            return None
        base = mod.package.split(".")
        if level > 1:
            base = base[:len(base) - (level - 1)]
        name = ".".join(base + ([dotted] if dotted else []))
        return name if name in self.modules else None

    def edges(self, mod: Module) -> list[Edge]:
        out: list[Edge] = []
        for node in ast.walk(mod.tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    target = self.absolute(mod, alias.name)
                    if target:
                        out.append(Edge(mod.name, target, node.lineno))
            elif isinstance(node, ast.ImportFrom):
                base = (self.relative(mod, node.level, node.module) if node.level
                        else self.absolute(mod, node.module or ""))
                if base is None:
                    continue
                plain = []
                is_package = self.modules[base].path.name == "__init__.py"
                for alias in node.names:
                    sub = f"{base}.{alias.name}" if is_package else None
                    if sub and sub in self.modules:
                        out.append(Edge(mod.name, sub, node.lineno))
                    else:
                        plain.append(alias.name)
                if plain:
                    out.append(Edge(mod.name, base, node.lineno, tuple(plain)))
        return [e for e in out if e.target != e.source]


# -- circles -----------------------------------------------------------------------------------

def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm, iterative; the components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    top = stack.pop()
                    on_stack.discard(top)
                    component.append(top)
                    if top == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return sorted(found)


def one_cycle(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """A shortest cycle through the component's first module (breadth first)."""
    members, start = set(component), component[0]
    parents: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph.get(node, ())):
                if child not in members:
                    continue
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(parents[path[-1]])
                    return [start] + path[::-1][1:] + [start] if len(path) > 1 else [start, node, start]
                if child not in parents:
                    parents[child] = node
                    nxt.append(child)
        frontier = nxt
    return component


def check_circles(edges: list[Edge], findings: Findings) -> None:
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.source, set()).add(e.target)
        graph.setdefault(e.target, set())
    for component in strongly_connected(graph):
        cycle = " -> ".join(one_cycle(graph, component))
        findings.circles.append(f"{{{', '.join(component)}}}: {cycle}")


# -- the core's layers -------------------------------------------------------------------------

def layer_of(name: str) -> int | None:
    """The layer of a core module (None: not placed)."""
    parts = name.split(".")
    if parts[0] != CORE:
        return None
    key = parts[1] if len(parts) > 1 else "__init__"
    for level, names in enumerate(LAYERS):
        if key in names:
            return level
    return None


def check_layers(modules: dict[str, Module], edges: list[Edge], findings: Findings) -> None:
    for name in sorted(modules):
        if name.split(".")[0] == CORE and layer_of(name) is None:
            findings.climbs.append(f"{modules[name].path}: {name} is not placed in the layer order (LAYERS)")
    for e in edges:
        low, high = layer_of(e.source), layer_of(e.target)
        if low is None or high is None or high <= low:
            continue
        findings.climbs.append(f"{modules[e.source].path}:{e.line}: {e.source} (layer {low}) imports "
                               f"{e.target} (layer {high})")


# -- private names -----------------------------------------------------------------------------

def private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def check_private(modules: dict[str, Module], resolver: Resolver, edges: list[Edge], findings: Findings) -> None:
    for e in edges:
        source, target = modules[e.source], modules[e.target]
        for n in e.names:
            if private(n):
                findings.private.append(f"{source.path}:{e.line}: imports {n} from {e.target}")
        leaf = e.target.rsplit(".", 1)[-1].rsplit("/", 1)[-1]
        if not e.names and private(leaf) and not same_package(source, target):
            findings.private.append(f"{source.path}:{e.line}: imports the private module {e.target}")
    for mod in modules.values():
        aliases = module_aliases(mod, resolver)
        for node in ast.walk(mod.tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and private(node.attr)):
                findings.private.append(f"{mod.path}:{node.lineno}: reads {node.attr} of {aliases[node.value.id]}")


def same_package(a: Module, b: Module) -> bool:
    """b is a module of a's own package (or a script beside a's)."""
    if a.package is not None:
        return b.package == a.package
    return b.package is None and a.path.parent == b.path.parent


def module_aliases(mod: Module, resolver: Resolver) -> dict[str, str]:
    """The local names under which a module holds other modules of the tree."""
    aliases: dict[str, str] = {}
    for node in ast.walk(mod.tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = resolver.absolute(mod, alias.name)
                if target and (alias.asname or "." not in alias.name):
                    aliases[alias.asname or alias.name] = target
        elif isinstance(node, ast.ImportFrom):
            base = (resolver.relative(mod, node.level, node.module) if node.level
                    else resolver.absolute(mod, node.module or ""))
            for alias in node.names if base else ():
                sub = f"{base}.{alias.name}"
                if sub in resolver.modules:
                    aliases[alias.asname or alias.name] = sub
    return aliases


# -- sizes -------------------------------------------------------------------------------------

# tokens that are not code: a line holding only these (and docstring lines) is not counted
NOT_CODE = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
            tokenize.ENCODING, tokenize.ENDMARKER}


def code_lines(text: str, tree: ast.Module) -> int:
    """The lines of a file that hold code: not blank, not only a comment, not part of a docstring
    (a string statement opening a module, class or function); a multi-line token counts every line."""
    lines: set[int] = set()
    for token in tokenize.generate_tokens(io.StringIO(text).readline):
        if token.type not in NOT_CODE:
            lines.update(range(token.start[0], token.end[0] + 1))
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) or not node.body:
            continue
        first = node.body[0]
        if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)):
            lines.difference_update(range(first.lineno, (first.end_lineno or first.lineno) + 1))
    return len(lines)


def check_sizes(root: Path, modules: dict[str, Module], findings: Findings) -> None:
    total = 0
    for mod in sorted(modules.values(), key=lambda m: m.path):
        if mod.name.split(".")[0] != CORE:
            continue
        text = (root / mod.path).read_text(encoding="utf-8")
        lines = len(text.splitlines())
        total += code_lines(text, mod.tree)
        if lines > MAX_FILE:
            findings.sizes.append(f"{mod.path}: {lines} lines (at most {MAX_FILE})")
        for node in ast.walk(mod.tree):
            length = (node.end_lineno or node.lineno) - node.lineno + 1 if hasattr(node, "lineno") else 0
            if isinstance(node, ast.ClassDef) and length > MAX_CLASS:
                findings.sizes.append(f"{mod.path}:{node.lineno}: class {node.name} is {length} lines "
                                      f"(at most {MAX_CLASS})")
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and length > MAX_FUNCTION:
                findings.sizes.append(f"{mod.path}:{node.lineno}: function {node.name} is {length} lines "
                                      f"(at most {MAX_FUNCTION})")
    findings.core_lines = total
    if total > CORE_LINE_BUDGET:
        findings.sizes.append(f"{CORE}/: {total} code lines in all (at most {CORE_LINE_BUDGET})")
    if total > CORE_LINE_CEILING:
        findings.sizes.append(f"{CORE}/: {total} code lines in all, above the ceiling {CORE_LINE_CEILING} "
                              "(take lines out, or raise CORE_LINE_CEILING in a commit naming the feature)")


# -- the command -------------------------------------------------------------------------------

def check(root: Path) -> Findings:
    modules = read_modules(root)
    resolver = Resolver(modules)
    edges = [e for mod in modules.values() for e in resolver.edges(mod)]
    findings = Findings()
    check_circles(edges, findings)
    check_layers(modules, edges, findings)
    check_private(modules, resolver, edges, findings)
    check_sizes(root, modules, findings)
    return findings


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1],
                   help="the repository to check (default: the one holding this script)")
    args = p.parse_args(argv)
    findings = check(args.root.resolve())
    for kind, lines in findings.kinds().items():
        for line in lines:
            print(f"{kind}: {line}")
    counts = ", ".join(f"{len(lines)} {kind}" for kind, lines in findings.kinds().items())
    print(f"{CORE}/ has {findings.core_lines} code lines (budget {CORE_LINE_BUDGET}, ceiling {CORE_LINE_CEILING}); "
          f"found {counts}")
    return 1 if any(findings.kinds().values()) else 0


if __name__ == "__main__":
    sys.exit(main())
