"""Score a mesh file against a scene's ground truth, or re-score saved held-out renders.

    python tools/score.py --mesh out/room/mesh.ply --scene scenes/room.yaml
    python tools/score.py --mesh mesh.ply --scene ../shared/data/livingroom1 --gt gt.ply
    python tools/score.py --renders out/bench/livingroom1/heldout.npz
    python tools/score.py --renders heldout.npz --into bench.json

Mesh mode: the culling of unseen ground truth is recomputed from the scene's frames and poses (the same
--frames / --stride / --width / --holdout as the run that made the mesh; held-out frames do not count as
seen). The ground truth is the source's own mesh for synthetic scenes, else --gt. Metrics as in
warpgs.eval.evaluate: accuracy / completion in cm, their ratios at 1, 3 and 5 cm, F-scores. Renders mode: PSNR,
SSIM and LPIPS of the views in a heldout.npz written by bench.py or baseline_tsdf.py (float images, or 8-bit
ones from bench.py --renders-8bit); --into adds the figures its record lacks (LPIPS, where the machine that ran it
had no LPIPS weights) to that bench.json and says so in its note, keeping the figures it has.
Prints the figures as JSON (and writes them to --json when given).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scene_args import add_scene_arguments, load_scene, scene_frames  # noqa: E402
from scoring import add_scoring_arguments, score_mesh_against  # noqa: E402
from tool_runs import run_tool, write_result  # noqa: E402

from warpgs.errors import ConfigError, DataError  # noqa: E402


def read_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices Vx3 float64, faces Fx3 int32) of a .ply / .obj triangle mesh."""
    import trimesh

    if not Path(path).is_file():
        raise DataError(f"{path}: mesh file does not exist")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many kinds for unreadable files
        raise DataError(f"{path}: not a readable triangle mesh: {err}") from None
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int32)


def score_mesh(args) -> dict:
    from warpgs.device import resolve_device
    from warpgs.sources import open_source

    cfg = load_scene(args)
    device = resolve_device(args.device)
    source = open_source(cfg.source, device=device)
    gt = read_mesh(args.gt) if args.gt else source.ground_truth_mesh()
    if gt is None:
        raise ConfigError("command line", "--gt", f"the {cfg.source.type} source has no ground-truth mesh: pass --gt")
    vertices, faces = read_mesh(args.mesh)
    seen_frames = [frame for frame, held in scene_frames(cfg, args, source) if not held]
    result = {"mesh": args.mesh, "scene": cfg.name, "frames": len(seen_frames),
              **score_mesh_against(gt, vertices, faces, seen_frames, args, device)}
    return result


def score_saved_renders(path: str) -> dict:
    from warpgs.eval.image_metrics import mean_view_metrics

    try:
        data = np.load(path)
        renders, targets, valid = data["render"], data["target"], data["valid"]
    except (OSError, KeyError, ValueError) as err:
        raise DataError(f"{path}: not a heldout.npz (render, target, valid): {err}") from None
    eight_bit = renders.dtype == np.uint8  # (bench.py --renders-8bit)
    if eight_bit:
        renders, targets = renders / 255.0, targets / 255.0
    scores = mean_view_metrics(renders, targets, valid)
    return {"renders": path, "eight_bit": bool(eight_bit), **{f"heldout_{k}": v for k, v in scores.items()}}


def fill_record(record_path: str, scores: dict) -> None:
    """Add to the bench record at record_path the figures of `scores` it lacks (missing or null), with a note
    naming them; written back in place."""
    path = Path(record_path)
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DataError(f"{path}: not a readable bench record: {err}") from None
    added = sorted(k for k, v in scores.items() if k.startswith("heldout_") and record.get(k) is None)
    record.update({k: scores[k] for k in added})
    if added:
        eight_bit = " from renders rounded to 8 bits" if scores.get("eight_bit") else ""
        note = f"{', '.join(added)} scored afterwards by tools/score.py --renders{eight_bit}"
        record["note"] = f"{record['note']}; {note}" if record.get("note") else note
    write_result(path, record)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mesh", help="reconstructed mesh (.ply or .obj)")
    p.add_argument("--gt", help="ground-truth mesh (default: the synthetic source's own)")
    p.add_argument("--samples", type=int, default=200_000, help="points sampled per mesh (default 200000)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--renders", help="a heldout.npz to score instead of a mesh")
    p.add_argument("--json", help="also write the figures to this file")
    p.add_argument("--into", metavar="RECORD", help="with --renders: add the figures this bench.json lacks to it")
    add_scene_arguments(p)
    add_scoring_arguments(p)
    # --scene is needed for meshes only
    for action in p._actions:
        if action.dest == "scene":
            action.required = False
    args = p.parse_args(argv)
    if args.into and not args.renders:
        raise ConfigError("command line", "--into", "needs --renders")
    if args.renders:
        result = score_saved_renders(args.renders)
        if args.into:
            fill_record(args.into, result)
    elif args.mesh and args.scene:
        result = score_mesh(args)
    else:
        raise ConfigError("command line", "", "give --mesh and --scene, or --renders")
    if args.json:
        write_result(Path(args.json), result)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    run_tool(main)
