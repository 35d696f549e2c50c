"""The code blocks of README.md and docs/*.md: found, run as a user would paste them, and the generated ones rewritten.

Every fenced block is run by tests/test_readme.py unless an HTML comment just above it says
otherwise:

- ``<!-- readme-test: continues -->``: runs after the block before it, in the same folder and the
  same process (the sources are joined);
- ``<!-- readme-test: skip (why) -->``: not run (installs, long commands listed for the record);
- ``<!-- readme-output: COMMAND -->``: a sample output: the block is ``$ COMMAND`` and what the
  command prints, rewritten from a real run;
- ``<!-- readme-generated: command-reference -->``: the usage of every ``onnx-surgery`` command,
  rewritten from the argparse parsers of ``onnx_surgery/cli.py``.

``python scripts/readme_outputs.py`` rewrites the generated blocks of README.md and docs/*.md in place (run it after a change
to the command's output or options); ``--check`` only says which differ (exit 1).  Commands run in
a temporary folder with ``models/`` linked in, as if pasted at the root of a fresh clone.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MARK = re.compile(r"^<!-- readme-(test|output|generated): *(.*?) *-->$")
FENCE = re.compile(r"^```(\S*)\s*$")
USAGE_WIDTH = 110
# Environment a user's shell has: no test-suite settings that hide library output.
HIDDEN_BY_TESTS = ("TF_CPP_MIN_LOG_LEVEL",)


@dataclass(frozen=True)
class Block:
    """One fenced block: ``first`` and ``last`` index its content lines in the file (0-based, last exclusive)."""
    path: Path
    line: int  # 1-based line of the opening fence, for messages
    section: str  # the heading above it, with a number when the section has several blocks
    lang: str
    text: str
    kind: str  # "run", "continues", "skip", "output" or "generated"
    arg: str  # the skip's reason, the output's command, the generated block's name
    first: int
    last: int

    @property
    def name(self) -> str:
        return f"{self.path.name}:{self.line}"

    @property
    def test_id(self) -> str:
        """Stable while lines move: the section's slug."""
        return re.sub(r"[^a-z0-9]+", "-", self.section.lower()).strip("-")


def blocks(path: Path = README) -> list[Block]:
    lines = path.read_text().split("\n")
    out: list[Block] = []
    section, count = path.stem, 0
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            if lines[i].startswith("#"):
                section, count = lines[i].lstrip("# ").strip(), 0
            i += 1
            continue
        count += 1
        end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
        kind, arg = "run", ""
        k = i - 1
        while k >= 0 and lines[k].startswith("<!--"):
            mark = MARK.match(lines[k])
            if mark:
                kind, arg = _kind(mark.group(1), mark.group(2), path, i + 1)
            k -= 1
        out.append(Block(path, i + 1, section if count == 1 else f"{section} {count}", m.group(1), "\n".join(lines[i + 1:end]) + "\n", kind, arg, i + 1, end))
        i = end + 1
    return out


def _kind(tag: str, value: str, path: Path, line: int) -> tuple[str, str]:
    if tag == "test":
        word, _, why = value.partition(" ")
        if word == "continues":
            return "continues", ""
        if word == "skip" and why.strip("() "):
            return "skip", why.strip("() ")
        raise ValueError(f"{path.name}:{line}: readme-test takes 'continues' or 'skip (why)', not {value!r}")
    return ("output" if tag == "output" else "generated"), value


def chains(found: list[Block]) -> Iterator[list[Block]]:
    """The runnable blocks, each with the blocks it continues."""
    chain: list[Block] = []
    for b in found:
        if b.kind == "continues":
            if not chain:
                raise ValueError(f"{b.name}: continues no runnable block")
            chain.append(b)
            continue
        if chain:
            yield chain
        chain = [b] if b.kind == "run" else []
    if chain:
        yield chain


def user_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in HIDDEN_BY_TESTS}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.setdefault("MPLBACKEND", "Agg")
    return env


def prepare(folder: Path) -> None:
    """Make ``folder`` look like the root of a checkout to the README's commands."""
    link = folder / "models"
    if not link.exists():
        link.symlink_to(ROOT / "models", target_is_directory=True)


def chain_source(chain: list[Block]) -> str:
    """What runs for ``chain``: its blocks' sources joined, as one paste."""
    return "\n".join(b.text for b in chain)


def chain_env() -> dict[str, str]:
    """The environment a chain runs in: a user's, with one torch/BLAS thread (on a small machine
    shared with other jobs, two threads per process make torch's training many times slower; the
    suite's one_torch_thread says the same)."""
    return {**user_env(), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}


def run_chain(chain: list[Block], folder: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """Run the joined sources of ``chain`` in ``folder``: python blocks with ``python -``, the rest with bash."""
    source = chain_source(chain)
    if chain[0].lang == "python":
        cmd = [sys.executable, "-"]
    else:
        cmd = ["bash", "-euo", "pipefail", "-s"]
        source = _without_install(_console_commands(source))
    prepare(folder)
    return subprocess.run(cmd, check=False, input=source, cwd=folder, env=chain_env(), capture_output=True, text=True,
                          timeout=timeout)


def _without_install(source: str) -> str:
    """A set-up command (`pip install ... && onnx-surgery ...`) without its install: the suite runs on
    an installed checkout, and a fresh machine's install is what .ci/run proves."""
    return re.sub(r"^pip install [^&\n]*&&\s*", "", source, flags=re.M)


def _console_commands(source: str) -> str:
    """A console block (``$ cmd`` lines) runs its commands; a plain bash block runs as it is."""
    lines = source.split("\n")
    if any(line.startswith("$ ") for line in lines):
        return "\n".join(line[2:] for line in lines if line.startswith("$ ")) + "\n"
    return source


def command_output(command: str, folder: Path) -> str:
    """What ``command`` prints (stdout, then stderr) when pasted at the root of a checkout."""
    prepare(folder)
    r = subprocess.run(["bash", "-c", command], check=False, cwd=folder, env=user_env(), capture_output=True, text=True,
                       timeout=600)
    return r.stdout + r.stderr


def parsers() -> list[argparse.ArgumentParser]:
    """The parser of every ``onnx-surgery`` command, formatting at USAGE_WIDTH columns (not the terminal's)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from onnx_surgery import cli

    found = [cli.main_parser()] + [make() for make, _ in cli.COMMANDS.values()]
    for p in found:
        cls = p.formatter_class
        p.formatter_class = lambda prog, cls=cls: cls(prog, width=USAGE_WIDTH)  # type: ignore[misc]
    return found


def command_reference() -> str:
    """The usage line of every command, from the parsers themselves."""
    usages = []
    for p in parsers():
        usage = p.format_usage().rstrip().split("\n")  # continuation lines indented under "usage: "
        usages += [usage[0].removeprefix("usage: ")] + [line.removeprefix(" " * len("usage: ")) for line in usage[1:]]
    return "\n".join(usages) + "\n"


def command_help() -> list[tuple[str, str]]:
    """Each command's name and its whole ``--help``, from the parsers (the site's command reference)."""
    return [(p.prog, p.format_help()) for p in parsers()]


def generated(block: Block, folder: Path) -> str:
    """What ``block`` should hold."""
    if block.kind == "output":
        return f"$ {block.arg}\n{command_output(block.arg, folder)}"
    if block.arg == "command-reference":
        return command_reference()
    raise ValueError(f"{block.name}: no generator named {block.arg!r}")


def refresh(path: Path = README, check: bool = False) -> list[str]:
    """Rewrite (or with ``check``, only compare) every generated block of ``path``; the names of those that differ."""
    lines = path.read_text().split("\n")
    stale = []
    targets = [b for b in blocks(path) if b.kind in ("output", "generated")]
    with tempfile.TemporaryDirectory() as tmp:
        for b in reversed(targets):  # from the end, so earlier line numbers stay valid
            folder = Path(tmp) / str(b.line)  # each command in a fresh folder
            folder.mkdir()
            want = generated(b, folder).rstrip("\n").split("\n")
            if lines[b.first:b.last] != want:
                stale.append(b.name)
                lines[b.first:b.last] = want
    if stale and not check:
        path.write_text("\n".join(lines))
    return sorted(stale, key=lambda n: int(n.rsplit(":", 1)[1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only report the blocks that differ (exit 1 if any)")
    args = ap.parse_args(argv)
    pages = [README] + sorted((ROOT / "docs").glob("*.md"))
    stale = [name for page in pages for name in refresh(page, check=args.check)]
    for name in stale:
        print(f"{name}: {'differs' if args.check else 'rewritten'}")
    if not stale:
        print("every generated block is current")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
