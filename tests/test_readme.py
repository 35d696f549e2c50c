"""Every code block of README.md and docs/*.md runs as a user would paste it (issue 26).

Each runnable block (with the blocks that continue it) runs in a fresh temporary folder with the
checkout's `models/` linked in, as at the root of a fresh clone: python blocks with `python -`,
bash and console blocks with bash. It must exit 0, print none of the library noise the
converters silence, and write only files that .gitignore covers at the root of a checkout. The
generated blocks (sample outputs, the command reference) must be what
`python scripts/readme_outputs.py` would write. Block markers: see that script's docstring.

The python blocks run as `python -` in their own process, forked from one warm interpreter per
worker that has imported torch, SB3, the package and torch.export's tracer and built torch.onnx's
operator registry (tests/warm_python.py, WARM below), instead of paying about 3 s of CPU for those
imports each and 1.2 s for the registry at each dynamo export; the Hugging Face page keeps a fresh interpreter, so that
an import-order bug (torchvision before transformers) would still show, and TensorFlow is not
preloaded, so that the Keras block's own import shows TensorFlow's log noise if the converter
stops silencing it. The bash blocks run in bash, their commands in fresh interpreters.

Slow (about 95 s of CPU, 128 before the warm registry): the examples train the SB3 and RLlib agents they show and export with
torch's dynamo exporter."""
from __future__ import annotations

import importlib.util
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest
from warm_python import WarmPython

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("readme_outputs", ROOT / "scripts" / "readme_outputs.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["readme_outputs"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


RO = _script()
PAGES = [RO.README] + sorted((ROOT / "docs").glob("*.md"))  # the docs pages' blocks run too, once they have some
BLOCKS = [b for page in PAGES for b in RO.blocks(page)]
CHAINS = [c for page in PAGES for c in RO.chains(RO.blocks(page))]
# Lines a user should not see from a converter (torch's registry, TensorFlow's C++ info log).
NOISE = ("torchvision is not installed", "cpu_feature_guard", "single_machine.cc", "devices.cc:",
         "absl::InitializeLog", "Traceback")


# What the warm interpreter imports before it forks a block: what most blocks import first, and
# what a block's first dynamo export would import (torch.export's tracer, about 1.8 s of CPU);
# then torch's operator registry, which the exporter builds anew for every export (1.2 s), built
# once for the default opsets and copied by each export (tests/export_cache.py's warm_registry).
WARM = ["numpy", "onnx", "onnxruntime", "torch", "gymnasium", "stable_baselines3", "onnx_surgery",
        "onnx_surgery.converters.torch", "onnx_surgery.converters.sb3", "torch.onnx._internal.exporter._core",
        "torch._dynamo", "torch.export", "torch._functorch.aot_autograd", "networkx",
        f"{Path(__file__).resolve().parent / 'export_cache.py'}:warm_registry"]
COLD = ("huggingface.md",)  # pages whose python blocks start a fresh interpreter


@pytest.fixture(scope="module")
def warm():
    server = WarmPython(WARM, RO.chain_env())
    yield server
    server.close()


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _not_ignored(names: list[str]) -> list[str]:
    """The names that git would show as untracked at the root of the checkout."""
    if not names:
        return []
    r = subprocess.run(["git", "check-ignore", "--no-index", *names], check=False, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode in (0, 1), f"git check-ignore: {r.stderr}"  # 0: some ignored, 1: none
    ignored = set(r.stdout.split())
    return [n for n in names if n not in ignored]


@pytest.mark.parametrize("chain", CHAINS, ids=[c[0].test_id if c[0].path == RO.README else f"{c[0].path.stem}-{c[0].test_id}" for c in CHAINS])
def test_block_runs_as_pasted(chain, tmp_path, warm):
    cpu = _children_cpu()
    wall = time.perf_counter()
    if chain[0].lang == "python" and chain[0].path.name not in COLD:
        RO.prepare(tmp_path)
        r = warm.run(RO.chain_source(chain), tmp_path)
        cpu -= warm.cpu  # the forked run is the warm server's child, not ours
    else:
        r = RO.run_chain(chain, tmp_path)
    # shown by `pytest -rP`: the wall time depends on the machine's load, the CPU time less so
    print(f"{chain[0].name}: {time.perf_counter() - wall:.1f} s wall, {_children_cpu() - cpu:.1f} s CPU")
    assert r.returncode == 0, f"{chain[-1].name} failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    noise = [line for line in r.stderr.splitlines() if any(n in line for n in NOISE)]
    assert noise == [], f"{chain[-1].name} printed library noise:\n" + "\n".join(noise[:5])
    written = sorted(p.name for p in tmp_path.iterdir() if p.name != "models")
    assert _not_ignored(written) == [], "add these README outputs to .gitignore"


def test_generated_blocks_are_current():
    stale = [name for page in PAGES for name in RO.refresh(page, check=True)]
    assert stale == [], f"{stale}: run `python scripts/readme_outputs.py` and commit the page"


def test_every_block_is_run_or_says_why_not():
    kinds = [b.kind for b in BLOCKS]
    assert set(kinds) <= {"run", "continues", "skip", "output", "generated"}
    skipped = [b for b in BLOCKS if b.kind == "skip"]
    assert all(b.arg for b in skipped)
    assert len(skipped) <= 3, [b.name for b in skipped]  # keep skips few: installs and hours-long runs
    assert any(b.kind == "output" for b in BLOCKS) and any(b.kind == "generated" for b in BLOCKS)


def test_markers_are_checked(tmp_path):
    md = tmp_path / "x.md"
    md.write_text("<!-- readme-test: skip -->\n```bash\necho\n```\n")
    with pytest.raises(ValueError, match="skip \\(why\\)"):
        RO.blocks(md)
    md.write_text("```python\nx = 1\n```\n\n<!-- readme-test: continues -->\n```python\nprint(x)\n```\n"
                  "<!-- readme-test: skip (slow) -->\n```bash\nsleep 1000\n```\n")
    chains = list(RO.chains(RO.blocks(md)))
    assert [[b.line for b in c] for c in chains] == [[1, 6]]
    assert RO.run_chain(chains[0], tmp_path).stdout == "1\n"
