"""The one place where the experiments call onnx-surgery, through its public
API only: ``onnx_surgery.surgery`` and the converters' export/load_weights."""
from __future__ import annotations

from pathlib import Path

STRATEGIES = {"transfer": "preserve", "keep": "keep"}


def available() -> tuple[bool, str]:
    """Whether the public API the experiments need is importable."""
    try:
        import onnx_surgery

        onnx_surgery.surgery  # noqa: B018
    except Exception as e:  # pragma: no cover - depends on the core's progress
        return False, f"onnx_surgery.surgery: {e!r}"
    for mod in ("onnx_surgery.converters.torch", "onnx_surgery.converters.sb3"):
        try:
            __import__(mod)
        except Exception as e:  # pragma: no cover
            return False, f"{mod}: {e!r}"
    return True, ""


def transfer(old_path: str | Path, new_path: str | Path, strategy: str, out_path: str | Path,
             new_units: str = "keep", pairing: str = "auto") -> dict:
    """Surgery from the trained ``old_path`` onto the untrained ``new_path``.

    ``strategy`` is the variant name: ``transfer`` (onnx-surgery's default
    ``preserve``) or ``keep`` (Canal and Taschin's, 2020).  Writes the result to
    ``out_path`` and returns a JSON-able summary of the plan and verification."""
    import onnx_surgery

    init = STRATEGIES[strategy]
    res = onnx_surgery.surgery(str(old_path), str(new_path), init=init, new_units=new_units, pairing=pairing)
    res.save(str(out_path))
    ver = res.verification
    out = {"init": init, "new_units": new_units}
    for attr in ("max_abs_diff", "max_rel_diff", "preserved", "expected_preserve"):
        if hasattr(ver, attr):
            v = getattr(ver, attr)
            out[attr] = v if isinstance(v, (bool, int, float, str, type(None))) else str(v)
    try:
        out["plan"] = str(res.plan)
    except Exception as e:  # pragma: no cover
        out["plan"] = f"<unprintable plan: {e!r}>"
    return out


# The legacy TorchScript exporter: 0.2 s per model here against 10-20 s for the
# dynamo one, which matters with three exports per run and hundreds of runs.
DYNAMO = False


def export_torch(module, example, path, in_units: list[str], out_units: list[str]) -> None:
    from onnx_surgery.converters import torch as ct

    ct.export(module, (example,), str(path), units={"x": in_units, "y": out_units},
              input_names=["x"], output_names=["y"], dynamo=DYNAMO)


def load_torch(module, path) -> None:
    from onnx_surgery.converters import torch as ct

    ct.load_weights(module, str(path))


def relabel_layers(model, layers: dict[str, str]):
    """Give the layers whose id is a key of ``layers`` the id it maps to
    (through ``onnx_surgery.annotate``, which takes node names)."""
    import onnx_surgery
    from onnx_surgery.contract import LAYER_ID as key

    by_node = {}
    for node in model.graph.node:
        lid = next((p.value for p in node.metadata_props if p.key == key), None)
        if lid in layers:
            by_node[node.name] = layers[lid]
    missing = set(layers) - {lid for lid in layers if lid in {
        next((p.value for p in n.metadata_props if p.key == key), None) for n in model.graph.node}}
    if missing:
        raise ValueError(f"no layer with id(s) {sorted(missing)} in the exported model")
    return onnx_surgery.annotate(model, layers=by_node)


def export_sb3(algo, path, obs_units: list[str], action_units: list[str],
               layers: dict[str, str] | None = None) -> None:
    """Export with unit ids; ``layers`` renames layer ids (for instance the Q
    network's last Linear to ``q_out`` in the old and the new model, so that
    an inserted hidden layer is the new one, not the output)."""
    import onnx_surgery
    from onnx_surgery.converters import sb3

    model = sb3.export(algo, None, obs_units=obs_units, action_units=action_units, dynamo=DYNAMO)
    if layers:
        model = relabel_layers(model, layers)
    onnx_surgery.save(model, str(path))


def load_sb3(algo, path) -> None:
    from onnx_surgery.converters import sb3

    sb3.load_weights(algo, str(path))


def load_old_dqn(mdir: Path, env):
    """The old DQN agent as its training left it: weights, optimiser, exploration rate, replay buffer."""
    from stable_baselines3 import DQN

    old = DQN.load(mdir / "old_sb3.zip", env=env, device="cpu")
    old.load_replay_buffer(mdir / "old_buffer.pkl")
    return old


def continue_from(old_path, new_path, cfg: dict, new_algo, old_algo, new_units: str = "keep"):
    """Surgery with ``cfg``'s init and lever, then ``load_weights(new_algo, result,
    continue_from=old_algo, **cfg["carry"])``.  Returns (surgery summary, what was carried)."""
    import onnx_surgery
    from onnx_surgery.converters import sb3

    res = onnx_surgery.surgery(str(old_path), str(new_path), init=cfg["init"], new_units=new_units,
                               perturb=cfg.get("perturb"))
    ver = res.verification
    out = {"init": cfg["init"], "new_units": new_units, "perturb": res.perturbation,
           "max_abs_diff": ver.max_abs_diff, "preserved": ver.preserved,
           "expected_preserve": ver.expected_preserved, "plan": str(res.plan)}
    carried = sb3.load_weights(new_algo, res, continue_from=old_algo, **cfg["carry"])
    carried.pop("loaded", None)
    return out, carried
