"""The onnx-surgery command: a thin layer over the Python API."""

from __future__ import annotations

import argparse
import json
import sys
import traceback
import warnings
from pathlib import Path

from . import __version__, options
from .errors import NotPreservedError, SurgeryError

MAIN_HELP = """\
Carry the trained weights of OLD into the changed architecture NEW.

Layers are paired by id (node metadata onnx_surgery.layer_id), then by the exporter's
module or layer name, then by their place in the graph (--pairing, --pair); features, channels, hidden units and actions are paired by
unit id (model metadata onnx_surgery.units.<tensor>, else positional "0", "1", ...).
The output is NEW with its weights replaced, checked with onnxruntime against OLD.

other commands:
  onnx-surgery inspect MODEL      layers, ids and units as the tool sees them
  onnx-surgery annotate MODEL ... write unit ids and layer ids into a model
  onnx-surgery verify OLD NEW     compare two models on shared unit ids

exit codes: 0 done, 2 bad input or usage (nothing written),
            3 expected to preserve the old function but did not (nothing written unless --force)

example:
  onnx-surgery models/cartpole_obs2.onnx models/cartpole_obs4.onnx -o cartpole_obs4.trained.onnx
"""


class Parser(argparse.ArgumentParser):
    """argparse with the tool's one-line errors (exit 2): `--samples x` reads like `--samples 0`."""

    def error(self, message: str):
        self.exit(2, f"onnx-surgery: error: {message} (see {self.prog} --help)\n")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", help="show a traceback on errors")


def _verify_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("verification")
    g.add_argument(
        "--samples",
        type=int,
        help="random samples (batch rows) fed to both models (default: enough that every unit sees 64 input "
        "vectors, counting sequence steps and image positions; at least 4)",
    )
    g.add_argument("--seed", type=int, default=0, help="seed of the random samples (default 0)")
    g.add_argument("--atol", type=float, default=1e-5, help="absolute tolerance (default 1e-5)")
    g.add_argument("--rtol", type=float, default=1e-5, help="relative tolerance (default 1e-5)")
    g.add_argument(
        "--max-memory",
        default=None,
        metavar="BYTES",
        help="memory for the weights and activations of a verification (e.g. 2G, 512M): a model that does not "
        "fit runs as a chain of its own sub-graphs, one loaded at a time, and one that cannot be cut to fit is "
        "refused (default: the memory available; a model that does not fit it runs whole when it cannot be cut)",
    )


def _repeated(p: argparse.ArgumentParser, flag: str, metavar: str, help: str) -> None:
    """An option given once per item, collected in a list."""
    p.add_argument(flag, action="append", default=[], metavar=metavar, help=help)


def _rename_arg(p: argparse.ArgumentParser) -> None:
    _repeated(
        p, "--rename", "NEW=OLD", "pair the new model's input or output NEW with the old model's OLD (repeatable)"
    )


def main_parser() -> argparse.ArgumentParser:
    p = Parser(prog="onnx-surgery", description=MAIN_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("old", metavar="OLD", help="the trained model (.onnx)")
    p.add_argument("new", metavar="NEW", help="the changed, untrained model (.onnx)")
    p.add_argument(
        "-o",
        "--output",
        metavar="OUT",
        help="where to write the result (default: NEW's stem + .surgery.onnx beside NEW)",
    )
    p.add_argument(
        "--init",
        choices=options.INITS,
        default="preserve",
        help="preserve (default): new inputs and new units start with zero influence, new layers as identity; "
        "keep: only copy, everything else keeps the new model's initialisation (Canal and Taschin 2020); "
        "clone: new hidden units copy old units and the weights that read them are shared between "
        "the copies (Net2WiderNet; exact through norms for an integer growth factor)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="S",
        help="with --init clone: add noise of relative size S to the copies to break their symmetry",
    )
    p.add_argument(
        "--new-units",
        default="keep",
        metavar="keep|zero|mean|copy:ID",
        help="new output units (an added action): keep their new initialisation (default), zero them, "
        "the mean of the old units, or a copy of old unit ID",
    )
    p.add_argument(
        "--perturb",
        metavar="small:TOL|shrink:L:S",
        help="an init lever for the training that follows: small:TOL gives the zeroed columns of new inputs "
        "and units random values moving the outputs by at most TOL; shrink:L:S makes every weight "
        "L x its value + S x the new model's own (shrink and perturb, not preserving)",
    )
    p.add_argument("--report", metavar="REPORT.json", help="write the plan and verification as JSON")
    p.add_argument(
        "--picture",
        metavar="PLAN.png",
        help="draw each layer's weights coloured by origin: copied, zero, new (needs matplotlib)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the plan; write nothing")
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime comparison")
    p.add_argument("--force", action="store_true", help="write the output even when a preserving surgery differs")
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors (no plan, no progress bar)")
    p.add_argument(
        "--max-bytes", type=int, help="refuse models whose tensors need more bytes (default: 80%% of memory)"
    )
    _rename_arg(p)
    p.add_argument(
        "--pairing",
        choices=options.PAIRINGS,
        default="auto",
        help="how layers pair: ids (onnx_surgery.layer_id only), names (ids, then equal names), "
        "auto (default: ids, then names, then the structure of both graphs where names leave "
        "layers unpaired or contradict it)",
    )
    _repeated(
        p, "--pair", "OLD=NEW", "pair the old model's layer OLD with the new model's layer NEW by hand (repeatable)"
    )
    _verify_args(p)
    _common(p)
    p.add_argument("--version", action="version", version=f"onnx-surgery {__version__}")
    return p


def inspect_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="onnx-surgery inspect",
        description="Show layers, their ids, kinds, shapes and unit ids as onnx-surgery sees them.",
    )
    p.add_argument("model", metavar="MODEL")
    p.add_argument("--json", action="store_true", help="print JSON")
    _common(p)
    return p


def annotate_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="onnx-surgery annotate",
        description="Write unit ids and layer ids into a model's metadata (the annotation contract).",
        epilog="example: onnx-surgery annotate old.onnx -o old.ann.onnx --units obs=cart_velocity,pole_angle --layer fc1.weight=encoder",
    )
    p.add_argument("model", metavar="MODEL")
    p.add_argument("-o", "--output", metavar="OUT", required=True)
    _repeated(p, "--units", "TENSOR=id,id,...", "unit ids of a graph input or output, in order (repeatable)")
    _repeated(
        p, "--layer", "NODE_OR_WEIGHT=ID", "the layer id of a node, given by node name or weight name (repeatable)"
    )
    _repeated(p, "--axis", "TENSOR=AXIS", "the unit axis of a graph input")
    _common(p)
    return p


def verify_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="onnx-surgery verify",
        description="Run OLD and NEW in onnxruntime on the same samples (new input units zero) and compare shared outputs.",
    )
    p.add_argument("old", metavar="OLD")
    p.add_argument("new", metavar="NEW")
    p.add_argument("--json", action="store_true")
    _rename_arg(p)
    _verify_args(p)
    _common(p)
    return p


VERIFYING = ("samples", "seed", "atol", "rtol")  # the verification's options, as the API names them


def _verification(args: argparse.Namespace) -> int | None:
    """The verification's options checked; the memory it may use, in bytes (None: the default)."""
    max_memory = options.byte_size(args.max_memory, "--max-memory")
    options.verification(samples=args.samples, seed_value=args.seed, atol=args.atol, rtol=args.rtol, cli=True)
    return max_memory


def _checked_main(args: argparse.Namespace) -> tuple[dict[str, str], dict[str, str]]:
    """Every option of the surgery command, checked before anything is read: (rename, pairs)."""
    _verification(args)
    rename = options.items(args.rename, "--rename", "NEW", "OLD")
    pairs = options.items(args.pair, "--pair", "OLD", "NEW")
    options.surgery(
        init=args.init,
        noise=args.noise,
        pairing=args.pairing,
        rename=rename,
        pairs=pairs,
        max_bytes_value=args.max_bytes,
        cli=True,
    )
    first: dict[Path, str] = {}  # a file written -> the first option that names it
    for flag, v in (("-o", args.output), ("--report", args.report), ("--picture", args.picture)):
        path = Path(v).absolute() if v else None
        if path in first:
            raise options.OptionError(f"{flag} and {first[path]} name the same file {str(path)!r}")
        if path is not None:
            first[path] = flag
    return rename, pairs


def _default_output(new: str) -> Path:
    p = Path(new)
    return p.with_name(p.stem + ".surgery.onnx")


def run_main(args) -> int:
    from .api import plan as make_plan
    from .api import surgery
    from .report import plan_table, result_text

    rename, pairs = _checked_main(args)
    # the options of the plan, the same for a dry run and a surgery
    planned = {k: getattr(args, k) for k in ("init", "new_units", "max_bytes", "noise", "pairing")}
    planned.update(rename=rename, pairs=pairs)
    if args.dry_run:
        p = make_plan(args.old, args.new, **planned)
        if args.picture:
            _picture(p, args.picture, [args.old, args.new])
        if not args.quiet:
            print(plan_table(p))
        if args.report:
            _write_report(args.report, p.to_dict(), [args.old, args.new])
        return 0
    out = Path(args.output) if args.output else _default_output(args.new)
    from .io import check_output_path

    check_output_path(out, [args.old, args.new])
    if args.report:
        check_output_path(Path(args.report), [args.old, args.new, out])
    verifying = {k: getattr(args, k) for k in (*VERIFYING, "perturb")}
    verifying.update(verify=not args.no_verify, strict=not args.force, progress=False if args.quiet else None)
    verifying["max_memory"] = options.byte_size(args.max_memory, "--max-memory")
    try:
        result = surgery(args.old, args.new, **planned, **verifying)
    except NotPreservedError as exc:
        if not args.quiet and exc.result is not None:
            print(result_text(exc.result))
        if args.report and exc.result is not None:
            _write_report(args.report, exc.result.report(), [args.old, args.new, out])
        raise
    result.save(out)
    if args.picture:
        _picture(result.plan, args.picture, [args.old, args.new, out])
    if args.report:
        _write_report(args.report, result.report(), [args.old, args.new, out])
    if not args.quiet:
        print(result_text(result))
        print(f"\nwrote {out}")
    return 0


def _picture(plan, path, inputs):
    from .io import check_output_path
    from .picture import save_picture

    check_output_path(Path(path), inputs)
    save_picture(plan, path)


def _write_report(path, data, inputs):
    from .io import atomic_write_text

    atomic_write_text(Path(path), json.dumps(data, indent=2, default=str) + "\n", inputs)


def run_inspect(args) -> int:
    from .api import inspect
    from .report import inspect_text

    d = inspect(args.model)
    print(json.dumps(d, indent=2) if args.json else inspect_text(d))
    return 0


def run_annotate(args) -> int:
    from .api import annotate
    from .io import save

    units = {
        k: [u for u in v.split(",") if u != ""]
        for k, v in options.items(args.units, "--units", "TENSOR", "IDS", unique=False).items()
    }
    layers = options.items(args.layer, "--layer", "NODE_OR_WEIGHT", "ID", unique=False)
    axes = {}
    for k, v in options.items(args.axis, "--axis", "TENSOR", "AXIS", unique=False).items():
        try:
            axes[k] = int(v)
        except ValueError:
            raise SurgeryError(f"--axis {k}={v}: the axis must be an integer") from None
    if not units and not layers and not axes:
        raise SurgeryError("annotate: nothing to write; give --units, --layer or --axis")
    model = annotate(args.model, units=units, layers=layers, axes=axes)
    save(model, args.output, inputs=[args.model])
    print(f"wrote {args.output}")
    return 0


def run_verify(args) -> int:
    from .api import verify_models
    from .report import verification_text

    max_memory = _verification(args)
    rename = options.items(args.rename, "--rename", "NEW", "OLD")
    checks = {k: getattr(args, k) for k in VERIFYING}
    v = verify_models(args.old, args.new, **checks, rename=rename, max_memory=max_memory)
    print(json.dumps(v.as_dict(), indent=2) if args.json else verification_text(v))
    return 0 if v.preserved else 1


COMMANDS = {
    "inspect": (inspect_parser, run_inspect),
    "annotate": (annotate_parser, run_annotate),
    "verify": (verify_parser, run_verify),
}


def one_line(exc: BaseException) -> str:
    """The message on one line: control characters from the models (names, metadata) escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(exc))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in COMMANDS:
        make, run = COMMANDS[argv[0]]
        parser, argv = make(), argv[1:]
    else:
        parser, run = main_parser(), run_main
    args = parser.parse_args(argv)
    if not args.debug:
        # library warnings (numpy casts, onnx) would add lines to the one-line error; --debug shows them
        warnings.simplefilter("ignore")
    try:
        return run(args)
    except SurgeryError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"onnx-surgery: error: {one_line(exc)}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("onnx-surgery: interrupted; nothing written", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: say so in one line, keep the traceback behind --debug
        if args.debug:
            traceback.print_exc()
        print(
            f"onnx-surgery: internal error: {type(exc).__name__}: {one_line(exc)} (run with --debug for a traceback and "
            "please report it)",
            file=sys.stderr,
        )
        return 70


if __name__ == "__main__":
    sys.exit(main())
