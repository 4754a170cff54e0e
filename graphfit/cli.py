"""The ``graphfit`` command line: a thin shell over the library functions.

graphfit demo                               normals of the shipped demo cloud, with errors
graphfit estimate INPUT -o OUTPUT           normals of a point cloud file (PLY, XYZ, NPY, LAS/LAZ)
graphfit prepare-data MESHES OUT --validation NAME ...
                                            a PCPNet-format dataset from meshes, with splits
graphfit train --config FILE [--set KEY=VALUE ...] [--resume STATE]
graphfit evaluate --data ROOT --list FILE [--checkpoint PATH] [--json OUT]
"""

import argparse
import sys
from collections.abc import Sequence

__all__ = ["build_parser", "main"]


def _demo(args: argparse.Namespace) -> int:
    from graphfit.demo import run_demo

    run_demo(output_dir=args.output, progress=not args.quiet)
    return 0


def _load_model(checkpoint: str | None):
    from graphfit.inference import load_pretrained
    from graphfit.nn import GraphFit

    return load_pretrained() if checkpoint is None else GraphFit.from_checkpoint(checkpoint)


def _estimate(args: argparse.Namespace) -> int:
    from graphfit.inference import estimate_normals
    from graphfit.io import read_point_cloud, write_point_cloud

    cloud = read_point_cloud(args.input)
    normals = estimate_normals(
        cloud.points,
        model=_load_model(args.checkpoint),
        **({} if args.batch_size is None else {"batch_size": args.batch_size}),
        num_threads=args.threads,
        orient=args.orient,
        viewpoint=args.viewpoint,
        progress=not args.quiet,
        precision=args.precision,
        points_per_pass=args.points_per_pass,
        patch_neighbors=args.patch_neighbors,
    )
    write_point_cloud(args.output, cloud.points, normals)
    if not args.quiet:
        print(f"wrote {len(normals):,} points with normals to {args.output}")
    return 0


def _prepare_data(args: argparse.Namespace) -> int:
    from graphfit.training import prepare_dataset

    summary = prepare_dataset(
        args.meshes,
        args.out,
        args.validation,
        count=args.count,
        eval_count=args.eval_count,
        seed=args.seed,
    )
    print(
        f"wrote {len(summary['train_shapes'])} training and "
        f"{len(summary['validation_shapes'])} validation shapes to {args.out}"
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    from graphfit.training import load_train_config, parse_overrides, train

    config = load_train_config(args.config, parse_overrides(args.set))
    print(f"final checkpoint: {train(config, resume=args.resume, progress=not args.quiet)}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from graphfit.evaluation import evaluate
    from graphfit.nn import GraphFit

    model = GraphFit.from_checkpoint(args.checkpoint) if args.checkpoint else None
    report = evaluate(
        args.data,
        args.list,
        model=model,
        max_eval_points=args.max_eval_points,
        progress=not args.quiet,
        patch_neighbors=args.patch_neighbors,
    )
    print(report.format_table())
    if args.json:
        report.to_json(args.json)
    return 0


def _patch_neighbors(text: str) -> int | str:
    """--patch-neighbors: "auto", "model" or an int (estimate_normals checks the value)."""
    try:
        return int(text)
    except ValueError:
        return text


def _add_patch_neighbors(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--patch-neighbors",
        type=_patch_neighbors,
        default="auto",
        metavar="{auto,model,K}",
        help="the model's patches: auto (sized from the cloud's noise level), model (the "
        "model's own), or K: its points per patch drawn from K neighbours; default auto",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="graphfit", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", help="estimate normals of the shipped demo cloud")
    demo.add_argument(
        "-o",
        "--output",
        default="graphfit-demo",
        help="folder for the demo's files (default: ./graphfit-demo)",
    )
    demo.set_defaults(run=_demo)

    estimate = commands.add_parser("estimate", help="estimate the normals of a point cloud file")
    estimate.add_argument("input", help="point cloud: .ply, .xyz/.txt/.pts, .npy, .las/.laz")
    estimate.add_argument(
        "-o",
        "--output",
        required=True,
        help="output file with points and normals (format by extension)",
    )
    estimate.add_argument("--checkpoint", help="a GraphFit checkpoint (default: the shipped one)")
    estimate.add_argument("--threads", type=int, help="torch threads (default: torch's setting)")
    estimate.add_argument(
        "--batch-size", type=int, help="patches per pass (default: estimate_normals' default)"
    )
    estimate.add_argument(
        "--points-per-pass",
        type=int,
        default=1,
        help="points one network pass serves through its fitted jet (faster, a little less "
        "accurate); default 1",
    )
    estimate.add_argument(
        "--precision",
        choices=["float32", "bfloat16"],
        default="float32",
        help="arithmetic of the network's products; bfloat16 pays only on CPUs with native "
        "bfloat16 (AVX-512 BF16, AMX); default float32",
    )
    estimate.add_argument(
        "--orient",
        choices=["mst", "viewpoint"],
        help="orient the normals: mst (consistent, outward on closed shapes) "
        "or viewpoint (facing --viewpoint); default: unoriented",
    )
    estimate.add_argument(
        "--viewpoint",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="position the normals face, for --orient viewpoint",
    )
    _add_patch_neighbors(estimate)
    estimate.set_defaults(run=_estimate)

    prepare = commands.add_parser("prepare-data", help="sample a PCPNet-format dataset")
    prepare.add_argument("meshes", help="folder of triangle meshes")
    prepare.add_argument("out", help="output dataset folder")
    prepare.add_argument(
        "--validation", nargs="+", required=True, help="mesh names held out for validation"
    )
    prepare.add_argument("--count", type=int, default=100_000, help="points per shape")
    prepare.add_argument("--eval-count", type=int, default=5000, help="evaluation points")
    prepare.add_argument("--seed", type=int, default=0)
    prepare.set_defaults(run=_prepare_data)

    train = commands.add_parser("train", help="train a model from a TOML config")
    train.add_argument("--config", required=True, help="TOML file (see configs/)")
    train.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value (repeatable), e.g. --set batch_size=32",
    )
    train.add_argument("--resume", help="last_state.pt of an interrupted run, or its folder")
    train.set_defaults(run=_train)

    evaluation = commands.add_parser("evaluate", help="PCPNet-protocol evaluation")
    evaluation.add_argument("--data", required=True, help="PCPNet-format dataset folder")
    evaluation.add_argument("--list", required=True, help="shape list file")
    evaluation.add_argument("--checkpoint", help="model to evaluate (default: classical only)")
    evaluation.add_argument("--json", help="write the full report as JSON here")
    evaluation.add_argument(
        "--max-eval-points",
        type=int,
        help="evaluate the first N evaluation points of each shape (default: all)",
    )
    _add_patch_neighbors(evaluation)
    evaluation.set_defaults(run=_evaluate)

    for command in (demo, estimate, prepare, train, evaluation):
        command.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit code. Errors are one line on stderr, exit 1."""
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except Exception as error:  # noqa: BLE001  (any failure: one line and exit code 1)
        message = str(error).strip().splitlines()[0] if str(error).strip() else repr(error)
        print(f"graphfit {args.command}: error: {message}", file=sys.stderr)
        return 1
