"""Baseline: Open3D TSDF fusion of the same frames and poses, scored with the same metrics as warpgs.

    pip install open3d-cpu==0.19.0    # optional, not a warpgs dependency (the `baseline` extra)
    python tools/baseline_tsdf.py --scene scenes/room.yaml --voxel 0.01 --out out/room_tsdf

Every mapped frame (the frames bench.py maps for the same --frames / --stride / --width / --holdout) is
integrated into an `open3d.t.geometry.VoxelBlockGrid` (TSDF, weight and colour per voxel; 16^3-voxel
blocks; truncation `--trunc` voxels, 8 by default; depth beyond `--depth-max` metres ignored). The mesh
is extracted with marching cubes over the voxels whose weight (frames integrated) exceeds `--weight-threshold`
(0.5 by default: every voxel some frame observed; Open3D's own default of 3 drops surface that fewer than four
frames saw), written to mesh.ply, and scored against the ground truth where the source
has one, culled by the mapped frames exactly as for warpgs (warpgs.eval.evaluate). Held-out frames are rendered
by ray casting the extracted mesh (warpgs.sources.raycast, vertex colours interpolated at the hit) and scored with
PSNR / SSIM / LPIPS over the pixels with sensor depth, as bench.py scores warpgs' renders; pixels the mesh
does not cover stay black. (Open3D 0.19's own VoxelBlockGrid.ray_cast is not used: on this data it leaves
large parts of the image empty whenever it has to grow its range-map buffers, and hangs on image sizes its
range-map factor does not divide.)
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scene_args import add_scene_arguments, load_scene, scene_frames  # noqa: E402
from scoring import add_scoring_arguments, mesh_edges, score_held_out, score_mesh_against  # noqa: E402
from tool_runs import command_line, git_commit, run_tool, write_result  # noqa: E402

from warpgs.errors import ConfigError, DataError  # noqa: E402


def import_open3d():
    try:
        import open3d as o3d
    except ImportError:
        raise ConfigError("command line", "",
                          "the TSDF baseline needs Open3D: pip install open3d-cpu==0.19.0") from None
    return o3d


class TsdfFusion:
    """Open3D tensor TSDF volume on the CPU. voxel: metres; trunc: truncation in voxels; depth_max: metres;
    weight_threshold: meshing uses the voxels whose integration weight (frames) exceeds it."""

    def __init__(self, voxel: float, trunc: float = 8.0, depth_max: float = 5.0, weight_threshold: float = 0.5,
                 block_count: int = 40_000):
        o3d = import_open3d()
        self.o3d, self.core = o3d, o3d.core
        self.device = o3d.core.Device("CPU:0")
        self.trunc, self.depth_max, self.weight_threshold = trunc, depth_max, weight_threshold
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),
            attr_channels=((1), (1), (3)), voxel_size=voxel, block_resolution=16, block_count=block_count,
            device=self.device)

    def _camera(self, K, T_wc):
        c = self.core
        return (c.Tensor(np.asarray(K, np.float64), c.float64),
                c.Tensor(np.linalg.inv(np.asarray(T_wc, np.float64)), c.float64))  # extrinsic: world to camera

    def integrate(self, rgb: np.ndarray, depth: np.ndarray, K, T_wc):
        """One frame: rgb HxWx3 in [0, 1], depth HxW metres (0 = none)."""
        geo, c = self.o3d.t.geometry, self.core
        depth_image = geo.Image(c.Tensor(np.ascontiguousarray(depth, np.float32)))
        color_image = geo.Image(c.Tensor(np.ascontiguousarray(rgb, np.float32)))
        intrinsic, extrinsic = self._camera(K, T_wc)
        blocks = self.grid.compute_unique_block_coordinates(depth_image, intrinsic, extrinsic, 1.0, self.depth_max,
                                                            self.trunc)
        self.grid.integrate(blocks, depth_image, color_image, intrinsic, intrinsic, extrinsic, 1.0, self.depth_max,
                            self.trunc)

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Marching-cubes mesh: vertices Vx3 float64 metres, faces Fx3 int32, colours Vx3 in [0, 1]."""
        m = self.grid.extract_triangle_mesh(weight_threshold=self.weight_threshold).to_legacy()
        colors = np.asarray(m.vertex_colors) if m.has_vertex_colors() else np.zeros((len(m.vertices), 3))
        return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int32), np.clip(colors, 0.0, 1.0)

def render_mesh(vertices, faces, colors, K, T_wc, width: int, height: int, device) -> np.ndarray:
    """HxWx3 float32 colour of a vertex-coloured mesh seen from T_wc, black where no triangle is hit."""
    from warpgs.sources.raycast import MeshRaycaster

    hits = MeshRaycaster((vertices, faces), width, height, device).cast(K, T_wc)
    face, bary = hits.face.numpy(), hits.bary.numpy()
    hit = face >= 0
    corners = colors[faces[np.where(hit, face, 0)]]  # HxWx3 corners x 3 channels
    u, v = bary[..., :1], bary[..., 1:]
    rgb = u * corners[..., 0, :] + v * corners[..., 1, :] + (1.0 - u - v) * corners[..., 2, :]
    return np.where(hit[..., None], rgb, 0.0).astype(np.float32)


def _read_poses(path: str) -> dict[int, np.ndarray]:
    """{frame index: 4x4 camera-to-world} from an .npz of `index` (N) and `T_wc` (N x 4 x 4)."""
    try:
        with np.load(path) as poses:
            index, T_wc = poses["index"], poses["T_wc"]
    except (OSError, ValueError, KeyError) as err:
        raise DataError(f"{path}: not an .npz of frame index and T_wc poses ({err})") from err
    if T_wc.shape != (len(index), 4, 4):
        raise DataError(f"{path}: T_wc has shape {T_wc.shape}, expected ({len(index)}, 4, 4)")
    return {int(i): T for i, T in zip(index, T_wc.astype(np.float64))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(p)
    add_scoring_arguments(p)
    p.add_argument("--voxel", type=float, default=0.01, help="voxel size in metres (default 0.01)")
    p.add_argument("--trunc", type=float, default=8.0, help="TSDF truncation in voxels (default 8)")
    p.add_argument("--depth-max", type=float, default=5.0, help="ignore depth beyond this many metres (default 5)")
    p.add_argument("--weight-threshold", type=float, default=0.5,
                   help="mesh the voxels whose weight (frames) exceeds this (default 0.5)")
    p.add_argument("--poses", help="camera-to-world poses by frame index replacing the source's (an .npz of index and "
                                    "T_wc, as bench.py writes poses.npz where it aligns the poses to its map)")
    p.add_argument("--out", required=True, help="output folder (bench.json, mesh.ply, heldout.npz)")
    args = p.parse_args(argv)
    if args.voxel <= 0:
        raise ConfigError("command line", "--voxel", f"got {args.voxel}, expected a positive size in metres")

    from warpgs.device import peak_memory_mb, resolve_device
    from warpgs.io.export import write_mesh
    from warpgs.sources import open_source

    commit = git_commit()  # of the code this run loads, before anything can change the tree
    cfg = load_scene(args)
    device = resolve_device("cpu")  # renders the synthetic frames and runs the metric kernels
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    source = open_source(cfg.source, device=device)
    fusion = TsdfFusion(args.voxel, args.trunc, args.depth_max, args.weight_threshold)
    poses = _read_poses(args.poses) if args.poses else {}
    mapped, held_out, seconds = [], [], []
    for frame, hold in scene_frames(cfg, args, source):
        if frame.index in poses:
            frame = replace(frame, T_wc=poses[frame.index])
        if hold:
            held_out.append(frame)
            continue
        start = time.perf_counter()
        fusion.integrate(frame.rgb, frame.depth, frame.K, frame.T_wc)
        seconds.append(time.perf_counter() - start)
        mapped.append(frame)
    start = time.perf_counter()
    vertices, faces, colors = fusion.mesh()
    extract_seconds = time.perf_counter() - start
    result = {
        "method": f"open3d_tsdf_{100 * args.voxel:g}cm",
        "scene": cfg.name,
        "device": f"cpu ({platform.processor() or platform.machine()}), Open3D {fusion.o3d.__version__}",
        "commit": commit,
        "command": command_line(),
        "settings": {"frames": len(mapped), "held_out": len(held_out), "stride": cfg.source.stride,
                     "width": mapped[0].width if mapped else None, "height": mapped[0].height if mapped else None,
                     "voxel_m": args.voxel, "trunc_voxels": args.trunc, "depth_max_m": args.depth_max,
                     "weight_threshold": args.weight_threshold, "poses": "aligned" if args.poses else "given",
                     "depth_noise": cfg.source.depth_noise},
        "fps": len(seconds) / sum(seconds) if seconds else 0.0,
        "frame_ms_median": 1e3 * float(np.median(seconds)) if seconds else 0.0,
        "extract_ms": 1e3 * extract_seconds,
        "triangles": len(faces),
        **mesh_edges(faces),
        **peak_memory_mb(device),
    }
    if len(faces):
        result["mesh_mb"] = write_mesh(out_dir / "mesh.ply", vertices, faces, None, colors).stat().st_size / 2**20
    gt = source.ground_truth_mesh()
    if gt is not None:
        result.update(score_mesh_against(gt, vertices, faces, mapped, args, device))
    if held_out and len(faces):
        renders = [render_mesh(vertices, faces, colors, f.K, f.T_wc, f.width, f.height, device) for f in held_out]
        result.update(score_held_out(out_dir, held_out, renders))
    print(write_result(out_dir / "bench.json", result))
    return 0


if __name__ == "__main__":
    run_tool(main)
