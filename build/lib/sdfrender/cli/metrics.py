"""``sdfrender metrics``: a predicted mesh scored against a ground truth, printed as JSON (sdfrender.eval.mesh_metrics)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdfrender.cli.common import EXIT_OK
from sdfrender.utils.option_types import integer


def add_parser(commands) -> None:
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
    scorer.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import json

    from sdfrender.data.surface_samples import mesh_normalization, sample_in_frame
    from sdfrender.eval.mesh_metrics import mesh_metrics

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
