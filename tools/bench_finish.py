"""Time the finishing of a run's mesh: what `MeshStore.finished_mesh` and `Reconstructor.mesh()` add to the chunks'
triangles (open half-edges, small holes closed, boundary margin) and the `wp.Mesh` built from the result.

    python tools/bench_finish.py --run out/results/cpu/room --device cpu

`--run` is a tools/bench.py output folder: its mesh.ply holds the chunks' triangles first (bench.json's
`triangles`), then the hole faces and the margin, which are stripped and made again here with the meshing
settings of the record's scene (the defaults where it is not a built-in scene); the counts must come out as the
record has them, so the timing is of the same work. Each stage is timed `--runs` times after `--warmup`, and
the medians (milliseconds) are printed as JSON with the device.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_splat import median_ms  # noqa: E402
from tool_runs import run_tool, write_result  # noqa: E402

from warpgs.config import MeshingConfig, builtin_scene_path, load_config  # noqa: E402
from warpgs.errors import DataError  # noqa: E402
from warpgs.meshing.holes import with_small_holes_filled  # noqa: E402
from warpgs.meshing.margin import open_halfedges, open_halfedges_after, with_boundary_margin  # noqa: E402


def read_run(folder: Path) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(record, vertices, the chunks' faces, normals, colours) of a bench.py output folder."""
    import trimesh

    record_path, mesh_path = folder / "bench.json", folder / "mesh.ply"
    for path in (record_path, mesh_path):
        if not path.is_file():
            raise DataError(f"{path}: missing (--run must be a tools/bench.py output folder)")
    record = json.loads(record_path.read_text())
    mesh = trimesh.load(mesh_path, process=False)
    columns = mesh.metadata["_ply_raw"]["vertex"]["data"]
    normals = np.stack([columns["nx"], columns["ny"], columns["nz"]], axis=1).astype(np.float32)
    colors = np.stack([columns[c] for c in ("red", "green", "blue")], axis=1).astype(np.float32) / 255.0
    faces = np.asarray(mesh.faces, np.int32)[: record["triangles"]]
    return record, np.asarray(mesh.vertices, np.float32), faces, normals, colors


def meshing_of(scene: str) -> MeshingConfig:
    path = builtin_scene_path(scene)
    return load_config(path).meshing if path.is_file() else MeshingConfig()


def timed(fn, args, device) -> tuple[float, object]:
    """(median milliseconds of fn over args.runs after args.warmup, one result of it)."""
    return median_ms(fn, device, args.runs, args.warmup), fn()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a tools/bench.py output folder (bench.json, mesh.ply)")
    p.add_argument("--device", default="cpu", help="where the margin's way-out test and the wp.Mesh run")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--json", help="also write the figures to this file")
    args = p.parse_args(argv)

    from warpgs.device import resolve_device

    device = resolve_device(args.device)
    record, vertices, faces, normals, colors = read_run(Path(args.run))
    meshing = meshing_of(record["scene"])
    stored = (vertices, faces, normals, colors)
    ms = {}
    ms["open_edges"], open_edges = timed(lambda: open_halfedges(faces), args, device)
    ms["holes"], filled = timed(lambda: with_small_holes_filled(
        *stored, meshing.max_edge, meshing.normal_consistency, meshing.max_hole_edges, open_edges=open_edges[0]),
        args, device)
    ms["margin"], final = timed(lambda: with_boundary_margin(
        *filled, meshing.boundary_margin, device=device,
        open_edges=open_halfedges_after(*open_edges, filled[1][len(faces):])), args, device)
    points = wp.array(final[0], dtype=wp.vec3, device=device)
    indices = wp.array(final[1].astype(np.int32).ravel(), dtype=wp.int32, device=device)
    ms["wp_mesh"] = median_ms(lambda: wp.Mesh(points=points, indices=indices), device, args.runs, args.warmup)
    holes, margin = len(filled[1]) - len(faces), len(final[1]) - len(filled[1])
    if (holes, margin) != (record["hole_triangles"], record["margin_triangles"]):
        raise DataError(f"{args.run}: finishing gave {holes} hole and {margin} margin faces, the run "
                        f"{record['hole_triangles']} and {record['margin_triangles']}: other meshing settings?")
    result = {"run": args.run, "device": str(device), "faces": len(faces), "open_edges": len(open_edges[0]),
              "hole_faces": holes, "margin_faces": margin, "runs": args.runs, "median_ms": ms,
              "total_ms": sum(ms.values())}
    print(json.dumps(result, indent=2))
    if args.json:
        write_result(Path(args.json), result)
    return 0


if __name__ == "__main__":
    run_tool(main)
