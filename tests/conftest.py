import atexit
import os
import shutil
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# The suite runs as two pytest-xdist workers on two cores: one thread per worker (and per child
# process, which inherits this) instead of two threads each fighting for the same two cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")
# SB3 makes an empty log folder in /tmp for every learn() unless told where (thousands per run):
# one folder per process, removed at exit
if "SB3_LOGDIR" not in os.environ:
    os.environ["SB3_LOGDIR"] = tempfile.mkdtemp(prefix="sb3-logs-")
    atexit.register(shutil.rmtree, os.environ["SB3_LOGDIR"], True)


import pytest  # noqa: E402

from onnx_surgery.converters.torchvision_shim import prepare  # noqa: E402

prepare()  # tests import transformers and timm directly: torchvision (a CUDA build) must import first


@pytest.fixture(scope="session", autouse=True)
def dynamo_export_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    """torch's dynamo exports, traced once per session and shared by the xdist workers
    (tests/export_cache.py says what the key holds): a folder of the session's temporary root,
    which the workers' own folders sit in."""
    import export_cache

    root = tmp_path_factory.getbasetemp()
    export_cache.install((root.parent if "PYTEST_XDIST_WORKER" in os.environ else root) / "dynamo-exports")


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small nets and tiny convolutions run many times faster on one torch thread than on two
    on a 2-core machine shared with other work (SB3 tests ask for it with pytestmark)."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# The slowest files start first, so that the two workers end together instead of one of them
# finishing a long test alone at the end (xdist hands tests out in collection order). Each of
# these files says in its docstring why it is slow.
SLOW_FIRST = (  # by their CPU seconds (a per-test CPU plugin, whole suite, -n 2), the one-worker groups first
    "test_zoo_smoke.py",          # 80 s: four real-size zoo models exported and operated on (one worker)
    "test_hf.py",                 # 70 s: dynamo exports of three Hugging Face families (one worker)
    "test_experiments_smoke.py",  # 65 s: every experiment trains agents on a tiny budget (one worker)
    "test_converters_rllib.py",   # 40 s: Ray started once, two PPO agents trained a few iterations (one worker)
    "test_crash.py",              # 25 s: a 100 MB output written, then the command killed 40 times (one worker)
    "test_campaign_smoke.py",     # 17 s: the surgery campaign on its tiny budget (one worker)
    "test_continue.py",           # 11 s: the continue path's agents (one worker)
    "test_readme.py",             # 105 s: every README block, the examples' own training and exports
    "test_attention.py",          # 55 s: transformer encoders and decoders under both torch exporters
    "test_benchmarks_smoke.py",   # 37 s: the scale benchmark's every measurement on tiny pairs
    "test_converters_jax.py",     # 24 s: jax2onnx traces and onnxruntime checks of Flax modules
    "test_converters_torch.py",   # 24 s: every module family round-tripped under both torch exporters
    "test_relative_position_export.py",  # 23 s: timm's Swin and MaxViT blocks exported with dynamo
    "test_fuzz.py",               # 22 s: the CI fuzz's mutated cases
    "test_sb3_surgery.py",
    "test_layers.py",             # 19 s: each layer kind under both torch exporters
    "test_free_params.py",
    "test_tied_head_large.py",
    "test_default_ids.py",
    "test_hostile.py",
    "test_byte_identity.py",
    "test_docs_site.py",
    "test_clone.py",
    "test_wheel.py",
    "test_properties.py",
    "test_migration.py",
)


# Files whose module-scoped fixture or per-process cache is expensive (a sweep, a training run, a
# structure scan, test_hf's exports): all their tests go to one worker (`--dist loadgroup` in
# pyproject), so the fixture runs, and each model is exported, once, not once per worker.
ONE_WORKER = ("test_zoo_smoke.py", "test_experiments_smoke.py", "test_structure.py", "test_crash.py",
              "test_continue.py", "test_hf.py", "test_converters_rllib.py", "test_campaign_smoke.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: k for k, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
    for item in items:
        if item.path.name in ONE_WORKER:
            item.add_marker(pytest.mark.xdist_group(item.path.stem))
