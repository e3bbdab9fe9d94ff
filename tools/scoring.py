"""Scoring a run's outputs the same way in every tool (bench.py, baseline_tsdf.py, score.py): the mesh against the
ground truth culled to what the mapped frames saw, its edge topology, and renderings of held-out frames."""

from __future__ import annotations

import argparse
from pathlib import Path

from warpgs.eval.evaluate import CULLING
from warpgs.sources.frame import Frame

__all__ = ["add_scoring_arguments", "mesh_edges", "score_mesh_against", "score_held_out"]


def _incidence_degrees(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 < value <= 90.0:
        raise argparse.ArgumentTypeError(f"{text!r} is no angle in (0, 90] degrees")
    return value


def _positive_metres(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is no length in metres above 0")
    return value


def add_scoring_arguments(parser: argparse.ArgumentParser) -> None:
    """How score_mesh_against culls the ground truth: --culling, --max-incidence, --front-facing, --tolerance."""
    parser.add_argument("--culling", choices=CULLING, default="depth",
                        help="how ground truth no mapped camera saw is found: 'depth' (its depth against the "
                             "frame's, 5 cm; the results tables' method) or 'line_of_sight' (a ray cast against "
                             "the ground truth, 5 mm)")
    parser.add_argument("--max-incidence", type=_incidence_degrees, metavar="DEG",
                        help="with either culling, count only views that see the surface at most this obliquely "
                             "(degrees between its normal and the ray; default: any)")
    parser.add_argument("--front-facing", action="store_true",
                        help="with either culling, count only views from the side the ground truth's faces point "
                             "to (an oriented ground truth: outwards from objects, into rooms)")
    parser.add_argument("--tolerance", type=_positive_metres, metavar="M",
                        help="the culling's tolerance in metres (default 0.05 for 'depth', 0.005 for "
                             "'line_of_sight')")


def mesh_edges(faces) -> dict:
    """The mesh's open, non-manifold and flipped edge counts as record fields (mesh_open_edges, ...)."""
    from warpgs.eval.evaluate import edge_topology

    return {f"mesh_{k}": v for k, v in edge_topology(faces).items()}


def score_mesh_against(ground_truth, vertices, faces, mapped, args, device) -> dict:
    """Mesh metrics of (vertices, faces) against the ground truth (vertices, faces) culled to what the mapped
    frames saw (args.culling), with the culling, the fraction of ground-truth samples seen and how much of the
    seen ground truth the mapped frames' depth samples came near (measured ratios: the same for every method)."""
    from warpgs.eval.evaluate import GT_SAMPLES, measured_ratios, mesh_metrics, seen_ground_truth

    samples = getattr(args, "samples", GT_SAMPLES)
    options = {"max_incidence_deg": getattr(args, "max_incidence", None),
               "front_facing": getattr(args, "front_facing", False) or None,
               "tolerance": getattr(args, "tolerance", None)}
    options = {k: v for k, v in options.items() if v is not None}  # only those given
    seen, drawn = seen_ground_truth(*ground_truth, mapped, samples=samples, device=device, culling=args.culling,
                                    **options)
    named = {"tolerance": "culling_tolerance_m"}  # record fields: the options' names, tolerance with its unit
    return {"culling": args.culling, **{named.get(k, k): v for k, v in options.items()},
            **mesh_metrics(vertices, faces, *ground_truth, gt_points=seen, samples=samples, device=device),
            "ground_truth_seen_fraction": len(seen) / drawn, **measured_ratios(seen, mapped, device=device)}


def score_held_out(out_dir: Path, frames: list[Frame], renders: list, name: str = "heldout",
                   eight_bit: bool = False) -> dict:
    """Rendering metrics of the held-out frames (warpgs.eval.image_metrics, over the pixels with sensor depth),
    keyed <name>_*; the renders and targets are kept in out_dir/<name>.npz for re-scoring (tools/score.py
    --renders), as float images or, with `eight_bit`, rounded to 8 bits (about a sixth of the size)."""
    import numpy as np

    from warpgs.eval.image_metrics import mean_view_metrics

    if not frames:
        return {}
    targets, valid = [f.rgb for f in frames], [f.depth > 0 for f in frames]
    images = {"render": np.stack(renders), "target": np.stack(targets)}
    if eight_bit:
        images = {k: np.round(np.clip(v, 0.0, 1.0) * 255).astype(np.uint8) for k, v in images.items()}
    np.savez_compressed(out_dir / f"{name}.npz", **images, valid=np.stack(valid),
                        index=np.array([f.index for f in frames]))
    return {f"{name}_{k}": v for k, v in mean_view_metrics(renders, targets, valid).items()}
