"""The ``sdfrender`` command: each subcommand parses, builds its config and calls one function."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
from pathlib import Path

from . import __version__
from .config_cli import add_arguments, from_arguments
from .option_types import integer, number
from .shape_ids import shape_id_argument
from .splits import split_name_argument

# exit statuses of every command (README, "Exit status"): 0 done; 1 done, but some shapes failed (or, for
# regress, changed); 2 nothing done: bad input, usage or environment, said in one line; 130 interrupted
EXIT_OK, EXIT_FAILURES, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
RECONSTRUCT_RESOLUTION = 256


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad command line in one line (naming the option) and exits 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def doctor_command(args: argparse.Namespace) -> int:
    from .doctor import run_checks

    checks = run_checks()
    for check in checks:
        print(f"{'ok' if check.ok else 'FAIL':>4}  {check.name:<13} {check.detail}")
    failed = [check for check in checks if not check.ok]
    if failed:
        print(f"sdfrender doctor: {len(failed)} problem(s): {failed[0].detail}", file=sys.stderr)
        return EXIT_FAILURES
    print("everything needed is in place")
    return EXIT_OK


def prepare_command(args: argparse.Namespace) -> int:
    from .prepare import PrepareConfig, prepare_dataset

    config = from_arguments(PrepareConfig, args)
    summary = prepare_dataset(config, progress=not args.quiet)
    print(
        f"prepared {summary.prepared} shapes, {summary.skipped} already done, {summary.failed} failed; "
        f"dataset in {config.out}"
    )
    for failure in summary.failures:
        print(f"  failed: {failure}", file=sys.stderr)
    return EXIT_FAILURES if summary.failed else EXIT_OK


def train_command(args: argparse.Namespace) -> int:
    from model.spec import resolve_spec
    from model.training import TrainOptions

    from .dataset_training import train_on_dataset

    options = TrainOptions(device=args.device, precision=args.precision, resume=args.resume, progress=not args.quiet,
                           chunk_samples=args.chunk_samples)
    summary = train_on_dataset(resolve_spec(args.spec), args.data, args.split, args.out, options)
    if os.environ.get("RANK", "0") == "0":  # under torchrun only rank 0 reports
        print(f"trained {summary['shapes']} shapes to epoch {summary['epoch']}, loss {summary['loss']:.5f}; "
              f"experiment in {args.out}")
    return EXIT_OK


def reconstruct_command(args: argparse.Namespace) -> int:
    from model.field import default_precision
    from model.fitting import FitSpec

    from .reconstruct import reconstruct

    precision = default_precision() if args.precision == "auto" else args.precision
    fit = FitSpec(iterations=args.iterations, samples=args.samples, lr=args.lr, lr_drop_at=args.iterations // 2, precision=precision)
    manifest = reconstruct(args.experiment, args.split, args.data, args.input, args.resolution, fit,
                           args.original_frame, progress=not args.quiet)
    return _report_reconstruction(args.experiment, args.split, manifest)


def _report_reconstruction(experiment: Path, split: str, manifest: dict) -> int:
    failed = [record["error"] for record in manifest["shapes"].values() if record["status"] != "ok"]
    print(f"reconstructed {len(manifest['shapes']) - len(failed)} shapes of split {split!r}, {len(failed)} failed; "
          f"in {experiment / 'reconstructions' / split}")
    for error in failed:
        print(f"  failed: {error}", file=sys.stderr)
    return EXIT_FAILURES if failed else EXIT_OK


def evaluate_command(args: argparse.Namespace) -> int:
    from model.checkpoint import require_checkpoint
    from model.field import default_precision
    from model.fitting import FitSpec

    from .evaluate import evaluate
    from .reconstruct import ReconstructionLayout, reconstruct
    from .rigs import load_rig

    require_checkpoint(args.experiment)  # before offering to reconstruct
    load_rig(args.rig)  # a bad rig is refused before any work
    if not ReconstructionLayout(args.experiment, args.split).manifest.is_file():
        print(f"evaluate: no reconstructions of split {args.split!r} yet; running 'sdfrender reconstruct' with its "
              "defaults first", file=sys.stderr)
        fit = FitSpec(precision=default_precision())
        manifest = reconstruct(args.experiment, args.split, args.data, "sdf", RECONSTRUCT_RESOLUTION, fit,
                               progress=not args.quiet)
        _report_reconstruction(args.experiment, args.split, manifest)
    report = evaluate(args.experiment, args.split, args.data, images=not args.no_images, evaluator=args.evaluator,
                      rig=args.rig, progress=not args.quiet)
    eval_folder = args.experiment / "eval"
    print(f"{report['shapes_ok']} shapes scored, {report['shapes_failed']} failed; {eval_folder / 'metrics.json'}, "
          f"report: {eval_folder / 'report.html'}")
    for name, values in report["summary"].items():
        if values["mean"] is not None:
            print(f"  {name:<24} mean {values['mean']:.4f}  median {values['median']:.4f}")
    for shape_id, entry in report["shapes"].items():
        if entry["status"] != "ok":
            print(f"  failed: {entry.get('error') or shape_id}", file=sys.stderr)
    return EXIT_FAILURES if report["shapes_failed"] or not report["shapes_ok"] else EXIT_OK


def compare_command(args: argparse.Namespace) -> int:
    from .compare import compare

    compare(args.experiments, args.split, args.out)
    print((args.out / "compare.md").read_text(), end="")
    print(f"table and plots in {args.out}: compare.md, compare.csv, compare.html, chamfer.svg")
    return EXIT_OK


def regress_command(args: argparse.Namespace) -> int:
    from .regress import regress

    result = regress(args.experiment, args.update, args.shapes, args.evaluator, args.rig, progress=not args.quiet)
    for comparison in result.comparisons:
        if not comparison.passed:
            print(comparison.summary())
            if comparison.name in result.pages:
                print(f"  diff page: {result.pages[comparison.name]}")
    references = args.experiment / "regress" / "references"
    if result.stored:
        print(f"stored references of {len(result.stored)} shapes in {references}")
    if args.update or not result.comparisons:
        return EXIT_OK
    print(f"{len(result.comparisons) - len(result.changed)} of {len(result.comparisons)} shapes render as their references")
    return EXIT_FAILURES if result.changed else EXIT_OK


def metrics_command(args: argparse.Namespace) -> int:
    import json

    from .mesh_metrics import mesh_metrics
    from .surface_samples import mesh_normalization, sample_in_frame

    frame = mesh_normalization(args.gt) if args.frame == "gt" else None
    predicted = sample_in_frame(args.pred, args.points, frame, args.seed)
    truth = sample_in_frame(args.gt, args.points, frame, args.seed + 1)
    report = {
        "pred": str(args.pred), "gt": str(args.gt), "frame": args.frame, "points": args.points,
        "metrics": mesh_metrics(*predicted, *truth),
        "conventions": {
            "chamfer_deepsdf": "mean squared NN distance pred->gt plus gt->pred, x1000",
            "chamfer_l1": "0.5 * (mean NN distance pred->gt + gt->pred)",
            "normal_consistency": "0.5 * (mean |n_pred . n_gt(nn)| + gt->pred)",
            "fscore@t": "harmonic mean of precision (pred within t of gt) and recall (gt within t of pred)",
            "units": "unit-sphere frame of the GT (DeepSDF normalization)" if args.frame == "gt" else "as stored",
        },
    }
    print(json.dumps(report, indent=2))
    return EXIT_OK


def render_command(args: argparse.Namespace) -> int:
    import numpy as np

    from .folder_lock import exclusive_folder
    from .render import RenderError, render_turntable
    from .render_backend import use_backend
    from .rigs import load_rig
    from .shape_ids import shape_path

    rig = load_rig(args.rig).with_overrides(args.frames, args.resolution)
    if (args.mesh is None) == (args.shape is None):
        both = ", not both" if args.mesh is not None else ""
        raise RenderError(f"give either --shape ID (a shape of --experiment, default: the shipped model) or --mesh PATH{both}")
    if args.mesh is not None and args.experiment is not None:
        raise RenderError("--experiment goes with --shape; --mesh renders a mesh file alone")
    use_backend(args.device)
    if args.mesh is not None:
        from .prepare import load_normalized

        mesh, _ = load_normalized(args.mesh)
        out = args.out or Path("renders") / args.mesh.stem / rig.name
        with exclusive_folder(out, "render"):
            report = render_turntable(rig, out, gt_mesh=(mesh.vertices, mesh.faces), label=args.mesh.name,
                                      progress=not args.quiet, gt_source=str(args.mesh))
    else:
        from .experiment_shapes import load_shape
        from .shipped_default import shipped_experiment

        experiment = args.experiment or shipped_experiment()
        shape = load_shape(experiment, args.shape)
        if shape.gt_mesh is None:
            print(f"warning: {args.shape}: its dataset's GT mesh is not at hand; rendering the neural SDF alone", file=sys.stderr)
        # the shipped model's folder belongs to the installation: its renders go into the working directory
        out = args.out or shape_path((args.experiment or Path()) / "renders", args.shape) / rig.name
        with exclusive_folder(out, "render"):
            report = render_turntable(rig, out, shape.field, shape.gt_mesh, args.evaluator, label=args.shape,
                                      progress=not args.quiet, gt_source=shape.gt_source)
    seconds = [frame["seconds_neural"] for frame in report["frames"]]
    print(f"rendered {rig.frames} frames of {report['shape']} at {rig.resolution}^2 into {out} "
          f"(neural {np.median(seconds):.2f} s per frame, median)" if report["evaluator"] else
          f"rendered {rig.frames} frames of {report['shape']} at {rig.resolution}^2 into {out}")
    if report["image_metrics"]:
        print("  " + ", ".join(f"{name} {value:.4g}" for name, value in report["image_metrics"].items()))
    return EXIT_OK


def demo_command(args: argparse.Namespace) -> int:
    from .demo import run_demo

    report = run_demo(args.out, retrain=args.retrain, progress=not args.quiet)
    eval_folder = args.out / "experiment" / "eval"
    print(f"demo: {report['shapes_ok']} shapes of the {'retrained' if args.retrain else 'shipped'} default model evaluated; "
          f"metrics in {eval_folder / 'metrics.json'}, turntables in {eval_folder / 'renders'}/<class>/<id>/turntable.gif")
    for name, values in report["summary"].items():
        if values["mean"] is not None:
            print(f"  {name:<24} mean {values['mean']:.4f}  median {values['median']:.4f}")
    print(f"open the report: {eval_folder / 'report.html'}")
    return EXIT_OK


def slice_command(args: argparse.Namespace) -> int:
    from .sdf_slice import write_slice

    sdf = write_slice(args.mesh, args.out, args.axis, args.offset, args.resolution)
    print(f"wrote {args.out} ({(sdf < 0).mean():.1%} of the slice inside)")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    from model.fitting import FitSpec

    from .prepare import PrepareConfig
    from .render import DEFAULT_EVALUATOR
    from .sdf_evaluators import AUTO, EVALUATORS, resolve_evaluator

    # --evaluator of evaluate, regress and render: auto becomes the evaluator it stands for here
    evaluator_choice = dict(choices=(AUTO, *EVALUATORS), type=resolve_evaluator)
    fit_defaults = FitSpec()  # reconstruct's defaults are the fit's

    parser = OneLineParser(
        prog="sdfrender",
        description="Prepare, train, reconstruct, render and evaluate neural signed-distance shape models.",
    )
    parser.add_argument("--version", action="version", version=f"sdfrender {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    doctor = commands.add_parser("doctor", help="check versions, Dr.Jit's LLVM backend and a smoke render")
    doctor.set_defaults(run=doctor_command)

    prepare = commands.add_parser(
        "prepare",
        help="normalize meshes and sample signed distances into a DeepSDF-style dataset",
        description="Normalize meshes to the unit sphere, sample exact signed distances (signs from generalized "
        "winding numbers, robust to open part-soup meshes), surface points and splits. Resumable.",
    )
    add_arguments(prepare, PrepareConfig)
    prepare.add_argument("--quiet", action="store_true", help="no progress bar")
    prepare.set_defaults(run=prepare_command)

    trainer = commands.add_parser(
        "train",
        help="train a DeepSDF / AttentionSDF auto-decoder on a prepared dataset",
        description="Train an auto-decoder with DeepSDF's recipe. Under torchrun "
        "(torchrun --nproc_per_node N -m sdfrender train ...) the work is split across processes.",
    )
    trainer.add_argument("--spec", required=True, help="spec file, or a shipped spec name (e.g. deepsdf-cpu; see README)")
    trainer.add_argument("--data", type=Path, required=True, help="dataset folder made by prepare")
    trainer.add_argument("--out", type=Path, required=True, help="experiment folder to write")
    trainer.add_argument("--split", default="train", type=split_name_argument,
                         help="split of the dataset to train on (default: train)")
    trainer.add_argument("--device", choices=["cpu", "cuda", "auto"], default="auto",
                         help="where torch trains; auto: cuda where torch sees a GPU, else cpu (default: auto)")
    trainer.add_argument("--precision", choices=["fp32", "bf16"], default="fp32", help="bf16 autocast (default: fp32)")
    trainer.add_argument("--resume", action="store_true", help="continue the experiment from its last checkpoint")
    trainer.add_argument("--chunk-samples", type=integer(minimum=1), default=8192,
                         help="samples per forward/backward pass, at least 1; larger batches accumulate gradients "
                         "(default: 8192)")
    trainer.add_argument("--quiet", action="store_true", help="no progress bar")
    trainer.set_defaults(run=train_command)

    fitter = commands.add_parser(
        "reconstruct",
        help="fit codes to a split's shapes with the network frozen, and mesh them",
        description="Test-time optimization (DeepSDF's recipe) of every shape of a split, then coarse-to-fine "
        "marching cubes. Resumable; outputs in EXP/reconstructions/<split>/.",
    )
    fitter.add_argument("experiment", type=Path, help="experiment folder made by train")
    fitter.add_argument("--split", default="test", type=split_name_argument,
                        help="split of the dataset to reconstruct (default: test)")
    fitter.add_argument("--data", type=Path, help="dataset folder (default: the one the experiment was trained on)")
    fitter.add_argument("--input", choices=["sdf", "points", "learned"], default="sdf",
                        help="sdf: fit the SDF samples; points: fit the surface point cloud with normals "
                        "(0 on the points, +-0.005 along the normals); learned: no fitting, mesh the codes learned "
                        "in training (training shapes only) (default: sdf)")
    fitter.add_argument("--iterations", type=integer(minimum=1), default=fit_defaults.iterations,
                        help=f"Adam iterations, at least 1; lr drops 10x half-way (default: {fit_defaults.iterations})")
    fitter.add_argument("--samples", type=integer(minimum=2, multiple_of=2), default=fit_defaults.samples,
                        help=f"samples per iteration, half inside and half outside: an even number >= 2 "
                        f"(default: {fit_defaults.samples})")
    fitter.add_argument("--lr", type=number(above=0), default=fit_defaults.lr, help=f"learning rate, > 0 (default: {fit_defaults.lr:g})")
    fitter.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                        help="of the fit, and of meshing away from the surface (values near it are fp32); "
                             "auto: bf16 where the CPU has AVX-512 BF16 or AMX, else fp32 (default: auto)")
    fitter.add_argument("--resolution", type=integer(minimum=8, maximum=2048, multiple_of=4), default=RECONSTRUCT_RESOLUTION,
                        help="marching-cubes cells per axis: a multiple of 4 in [8, 2048] (coarse-to-fine meshing works in "
                        f"blocks of 4) (default: {RECONSTRUCT_RESOLUTION})")
    fitter.add_argument("--original-frame", action="store_true", help="also write meshes in each input mesh's frame")
    fitter.add_argument("--quiet", action="store_true", help="no progress bar")
    fitter.set_defaults(run=reconstruct_command)

    evaluator = commands.add_parser(
        "evaluate", help="mesh and image metrics of a split's reconstructions: EXP/eval/metrics.json, metrics.csv, report.html",
        description="Mesh metrics of each reconstruction against the dataset's surface samples, and image metrics of "
        "its sphere-traced SDF against Mitsuba renders of the GT mesh over the 'evaluation' rig (renders kept in "
        "EXP/eval/renders/ and reused by later runs), written to EXP/eval/metrics.json, metrics.csv and report.html. "
        "Runs 'reconstruct' with its defaults first when the split has no reconstructions. Conventions: README, 'Metric conventions'.",
    )
    evaluator.add_argument("experiment", type=Path, help="experiment folder with reconstructions")
    evaluator.add_argument("--split", default="test", type=split_name_argument,
                           help="split of the dataset whose reconstructions to evaluate (default: test)")
    evaluator.add_argument("--data", type=Path, help="dataset folder (default: the one the experiment was trained on)")
    evaluator.add_argument("--no-images", action="store_true", help="mesh metrics only: no renders, no image metrics")
    evaluator.add_argument("--evaluator", **evaluator_choice, default=DEFAULT_EVALUATOR,
                           help=f"SDF evaluator of the tracer, as for render (default: {DEFAULT_EVALUATOR})")
    evaluator.add_argument("--rig", default="evaluation", help="views of the image metrics: shipped rig name or rig JSON (default: evaluation)")
    evaluator.add_argument("--quiet", action="store_true", help="no progress bars")
    evaluator.set_defaults(run=evaluate_command)

    comparer = commands.add_parser(
        "compare", help="the ablation table (the AttentionSDF paper's Table 2) of evaluated experiments",
        description="One row per experiment, named by its spec's variant and ordered as in the paper's Table 2; "
        "chamfer mean and median, the other mesh metrics and the image metrics from each EXP/eval/metrics.json of "
        "the split. Writes compare.md, compare.csv, compare.html (with bar plots) and chamfer.svg into --out.",
    )
    comparer.add_argument("experiments", type=Path, nargs="+", help="evaluated experiment folders")
    comparer.add_argument("--split", default="test", type=split_name_argument,
                          help="the split all of them were evaluated on (default: test)")
    comparer.add_argument("--out", type=Path, default=Path("compare"), help="output folder (default: compare)")
    comparer.set_defaults(run=compare_command)

    guard = commands.add_parser(
        "regress", help="visual regression: compare an experiment's renders with its stored references",
        description="Render the experiment's training shapes over the 'regression' rig and compare depth and normal "
        "images with the references in EXP/regress/references/ (stored on first use or with --update). Exits 1 "
        "when a shape changed, with a diff page per changed shape in EXP/regress/changes/<id>/index.html. "
        "Comparison and tolerances: README, 'Visual regression'.",
    )
    guard.add_argument("experiment", type=Path, help="experiment folder made by train")
    guard.add_argument("--update", action="store_true", help="replace the references with this run's renders "
                       "(prints what changed)")
    guard.add_argument("--shapes", nargs="+", metavar="ID", type=shape_id_argument,
                       help="training shapes to render (default: all)")
    guard.add_argument("--evaluator", **evaluator_choice, default="torch",
                       help="SDF evaluator of the tracer; the references record the one they were made with, and a run "
                       "with another is refused until --update replaces them (default: torch, the same on every CPU)")
    guard.add_argument("--rig", default="regression", help="shipped rig name or rig JSON (default: regression)")
    guard.add_argument("--quiet", action="store_true", help="no progress bar")
    guard.set_defaults(run=regress_command)

    scorer = commands.add_parser(
        "metrics",
        help="score a predicted mesh or point cloud against a ground truth (Chamfer, normal consistency, F-score)",
        description="Prints JSON: chamfer_deepsdf (x1000), chamfer_l1, normal_consistency, fscore@0.01 and @0.02, "
        "on area-weighted surface samples, both sides in the ground truth's unit-sphere frame.",
    )
    scorer.add_argument("pred", type=Path, help="predicted mesh, or .npz with points and normals")
    scorer.add_argument("gt", type=Path, help="ground-truth mesh, or .npz with points and normals")
    scorer.add_argument("--points", type=integer(minimum=1), default=30000,
                        help="surface samples per side, at least 1 (default: 30000)")
    scorer.add_argument("--frame", choices=["gt", "as-is"], default="gt",
                        help="gt: normalize both with the GT's unit-sphere normalization; as-is: use coordinates as stored (default: gt)")
    scorer.add_argument("--seed", type=integer(minimum=0), default=0, help="seed of the surface sampling, >= 0 (default: 0)")
    scorer.set_defaults(run=metrics_command)

    renderer = commands.add_parser(
        "render",
        help="turntable renders of a neural SDF (Dr.Jit sphere tracing) beside its GT mesh (Mitsuba 3)",
        description="Per frame: depth and normal EXRs, PNG previews and error maps of the neural SDF and the "
        "ground-truth mesh seen through the same pixel-centre rays; a turntable GIF; render.json with timings "
        "and image metrics. Resumable: a rerun with the same arguments keeps the frames already rendered. "
        "See README, 'sdfrender render'.",
    )
    renderer.add_argument("--shape", type=shape_id_argument,
                          help="shape id <class>/<id>: a training or reconstructed shape of the experiment")
    renderer.add_argument("--experiment", type=Path, help="experiment folder (default: the shipped default model)")
    renderer.add_argument("--mesh", type=Path, help="render this mesh alone (normalized to the unit sphere as prepare does)")
    renderer.add_argument("--rig", default="turntable", help="shipped rig name (turntable, evaluation) or rig JSON file (default: turntable)")
    renderer.add_argument("--frames", type=integer(minimum=1), help="override the rig's frame count (at least 1)")
    renderer.add_argument("--resolution", type=integer(minimum=8, maximum=4096),
                          help="override the rig's image size in pixels, in [8, 4096]")
    renderer.add_argument("--evaluator", **evaluator_choice, default=DEFAULT_EVALUATOR,
                          help="how the tracer evaluates the network: Dr.Jit cooperative vectors, the torch module in "
                          "fp32, or torch marching in bf16 with fp32 near the surface; auto: torch-bf16 where the CPU "
                          "has AMX, else torch (default: auto)")
    renderer.add_argument("--device", choices=["cpu", "cuda", "auto"], default="auto",
                          help="Mitsuba and Dr.Jit backend: cpu (llvm_ad_rgb), cuda (cuda_ad_rgb); auto: cuda where "
                               "Dr.Jit has a CUDA backend, else cpu (default: auto)")
    renderer.add_argument("--out", type=Path, help="output folder (default: EXP/renders/<shape>/<rig>; with the shipped "
                          "model renders/<shape>/<rig>, with --mesh renders/<mesh>/<rig>, in the working directory)")
    renderer.add_argument("--quiet", action="store_true", help="no progress bar")
    renderer.set_defaults(run=render_command)

    demo = commands.add_parser(
        "demo", help="the whole loop on the shipped default model: prepare, mesh, render, evaluate (offline, minutes)",
        description="Prepares the default model's shapes (the shipped CC0 meshes and generated solids), meshes the "
        "model's codes, renders GT and neural turntables over the evaluation rig and writes mesh and image metrics. "
        "Resumable.",
    )
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    demo.add_argument("--retrain", action="store_true",
                      help="train the default model from scratch (scenes/default/default.json) instead of using the shipped one")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    demo.set_defaults(run=demo_command)

    slicer = commands.add_parser(
        "slice", help="write a PNG cross-section of a mesh's signed distance (to check signs by eye)"
    )
    slicer.add_argument("mesh", type=Path, help="mesh file; it is normalized to the unit sphere as prepare does")
    slicer.add_argument("--out", type=Path, required=True, help="PNG to write")
    slicer.add_argument("--axis", choices=["x", "y", "z"], default="z", help="axis normal to the plane (default: z)")
    slicer.add_argument("--offset", type=number(minimum=-1, maximum=1), default=0.0,
                        help="plane position along the axis, in [-1, 1] (default: 0)")
    slicer.add_argument("--resolution", type=integer(minimum=2, maximum=4096), default=256,
                        help="pixels per side, in [2, 4096] (default: 256)")
    slicer.set_defaults(run=slice_command)
    return parser


@contextlib.contextmanager
def _one_line_warnings():
    """Python warnings printed as the command's other warnings are: ``warning: message``, one line."""
    with warnings.catch_warnings():  # restores the way warnings are shown
        warnings.showwarning = lambda message, *_, **__: print(f"warning: {message}", file=sys.stderr)
        yield


def main(argv: list[str] | None = None) -> int:
    from model.array_files import ArrayFileError
    from model.checkpoint import CheckpointError
    from model.samples import SampleError
    from model.spec import SpecError
    from model.training import TrainingError

    from .compare import CompareError
    from .doctor import EnvironmentProblem
    from .experiment_shapes import ShapeNotFound
    from .folder_lock import FolderBusy, FolderNotWritable
    from .image_regression import RenderSetError
    from .mesh_loading import MeshError
    from .prepare import PrepareError
    from .reconstruct import ReconstructError
    from .regress import RegressError
    from .render import RenderError
    from .rigs import RigError
    from .shape_ids import ShapeIdError
    from .shipped_default import ShippedModelMissing
    from .splits import SplitError

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # --help, --version, or a bad command line (said in one line)
        return stop.code if isinstance(stop.code, int) else EXIT_USAGE
    try:
        with _one_line_warnings():
            return args.run(args)
    except (
        ArrayFileError, CheckpointError, CompareError, EnvironmentProblem, FolderBusy, FolderNotWritable, MeshError,
        PrepareError, ReconstructError, RegressError, RenderError, RenderSetError, RigError, SampleError, ShapeIdError,
        ShapeNotFound, ShippedModelMissing, SpecError, SplitError, TrainingError,
    ) as error:
        print(f"sdfrender {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as error:  # a file or folder that cannot be read or written (permissions, read-only, full disk)
        where = f"{error.filename}: " if error.filename else ""
        print(f"sdfrender {args.command}: error: {where}{error.strerror or error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        again = "run it again with --resume to continue from the last checkpoint" if args.command == "train" else \
            "run it again to resume"
        print(f"sdfrender {args.command}: interrupted; {again}", file=sys.stderr)
        return EXIT_INTERRUPTED
