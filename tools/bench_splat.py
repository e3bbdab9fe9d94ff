"""Benchmark the surfel rasterizer (forward, forward + backward) on a synthetic room, optionally against gsplat.

    python tools/bench_splat.py --device cuda:0 --gsplat --out bench_splat.json
    python tools/bench_splat.py --device cpu --sizes 2000 --width 320 --height 180

The scene: N surfels about 1 cm across (standard deviations 4-6 mm) on the walls, floor, ceiling and a few
boxes of a room seen from inside, 1-5 m away, all inside the view frustum; opacities U(0.4, 0.95), random
colours. Times are medians over --runs runs after --warmup runs, with the device synchronized around each.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

from warpgs.device import init_warp
from warpgs.mapping.splat import Rasterizer
from warpgs.mapping.surfels import SurfelGrads, Surfels

ROOM = (np.array([-3.0, -1.5, -1.0]), np.array([3.0, 1.5, 5.0]))  # camera axes: x right, y down, z forward
BOXES = [(np.array([-1.8, 0.4, 2.0]), np.array([-0.6, 1.5, 3.0])),
         (np.array([0.5, 0.8, 1.5]), np.array([1.6, 1.5, 2.3])),
         (np.array([-0.3, -0.4, 3.4]), np.array([0.7, 1.5, 4.2]))]


def _box_hits(d: np.ndarray, lo: np.ndarray, hi: np.ndarray, inside: bool):
    """Ray (origin 0, directions d) against an axis-aligned box: distance and axis of the hit face."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - 0.0) / d, (hi - 0.0) / d
    near_t, far_t = np.minimum(t0, t1), np.maximum(t0, t1)
    if inside:  # leaving the room: the first far face
        return far_t.min(1), far_t.argmin(1)
    enter, leave = near_t.max(1), far_t.min(1)
    t = np.where((enter <= leave) & (enter > 0), enter, np.inf)
    return t, near_t.argmax(1)


def frame_from_normals(n: np.ndarray, rng) -> np.ndarray:
    """Nx4 (x, y, z, w) quaternions with local Z along the unit normals n and a random spin."""
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    a = np.cross(n, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(n, a)
    phi = rng.uniform(0, 2 * np.pi, (len(n), 1))
    x = np.cos(phi) * a + np.sin(phi) * b
    y = np.cross(n, x)
    m = np.stack([x, y, n], 2)  # columns
    w = np.sqrt(np.maximum(1.0 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2], 1e-12)) / 2
    q = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / (4 * w), (m[:, 0, 2] - m[:, 2, 0]) / (4 * w),
                  (m[:, 1, 0] - m[:, 0, 1]) / (4 * w), w], 1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def room_surfels(n: int, K: np.ndarray, width: int, height: int, seed: int = 0):
    """n surfels on the room's surfaces where random pixel rays of the camera at the origin hit them."""
    rng = np.random.default_rng(seed)
    px = np.stack([rng.uniform(0, width - 1, n), rng.uniform(0, height - 1, n), np.ones(n)], 1)
    d = px @ np.linalg.inv(K).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, axis = _box_hits(d, *ROOM, inside=True)
    for lo, hi in BOXES:
        tb, ab = _box_hits(d, lo, hi, inside=False)
        closer = tb < t
        t, axis = np.where(closer, tb, t), np.where(closer, ab, axis)
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = -np.sign(d[np.arange(n), axis])  # face the camera
    means = d * t[:, None]
    scales = rng.uniform(0.004, 0.006, (n, 2))
    return means, frame_from_normals(normals, rng), scales, rng.uniform(0.4, 0.95, n), rng.uniform(0, 1, (n, 3))


def median_ms(fn, device, runs: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    wp.synchronize_device(device)
    times = []
    for _ in range(runs):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def bench_warpgs(scene, K, width, height, device, runs, warmup, max_keys, tile):
    means, quats, scales, opacities, colors = scene
    surfels = Surfels(len(means), device=device)
    surfels.append(means, quats, scales, opacities, colors)
    grads = SurfelGrads(surfels)
    raster = Rasterizer(device, width, height, max_keys=max_keys, tile=tile)
    rng = np.random.default_rng(1)
    grad_color = wp.array(rng.normal(size=(width * height, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    grad_depth = wp.array(rng.normal(size=width * height).astype(np.float32), dtype=float, device=device)
    T_wc = np.eye(4)
    raster.set_camera(K, T_wc)

    def forward():
        return raster.forward(surfels, with_counts=False)

    def forward_backward():
        out = raster.forward(surfels, with_counts=False)
        grads.zero_()
        raster.backward(out, grads, grad_color=grad_color, grad_depth=grad_depth)

    fwd = median_ms(forward, device, runs, warmup)
    fwd_counts = median_ms(lambda: raster.forward(surfels, with_counts=True), device, runs, warmup)
    fwd_bwd = median_ms(forward_backward, device, runs, warmup)
    out = forward()
    wp.synchronize_device(device)
    covered = float((out.front_id.numpy() >= 0).mean())
    mem = wp.get_mempool_used_mem_high(device) / 2**20 if wp.get_device(device).is_cuda else None
    return {"forward_ms": fwd, "forward_counts_ms": fwd_counts, "forward_backward_ms": fwd_bwd,
            "tile_keys": raster.num_keys if max_keys is None else None, "depth_coverage": covered, "peak_mem_mib": mem}


def bench_gsplat(scene, K, width, height, device, runs, warmup):
    import torch  # noqa: PLC0415 (optional dependency)
    from gsplat import rasterization, rasterization_2dgs  # noqa: PLC0415

    dev = torch.device(device)
    means, quats, scales, opacities, colors = scene

    def tensor(a):
        return torch.tensor(np.asarray(a, np.float32), device=dev, requires_grad=True)

    scales3 = np.concatenate([scales, np.full((len(scales), 1), 1e-6)], 1)
    args = {"means": tensor(means), "quats": tensor(quats[:, [3, 0, 1, 2]]), "scales": tensor(scales3),
            "opacities": tensor(opacities), "colors": tensor(colors[None])}
    view = {"viewmats": torch.eye(4, device=dev)[None], "Ks": torch.tensor(K, dtype=torch.float32, device=dev)[None],
            "width": width, "height": height, "render_mode": "RGB+ED"}
    grad_image = torch.randn(1, height, width, 4, device=dev)
    results = {}
    for name, fn in (("2dgs", rasterization_2dgs), ("3dgs", rasterization)):
        def forward(fn=fn):
            with torch.no_grad():
                return fn(**args, **view)[0]

        def forward_backward(fn=fn):
            image = fn(**args, **view)[0]
            (image * grad_image).sum().backward()

        def sync(_device):
            torch.cuda.synchronize(dev)

        fwd = median_ms_torch(forward, sync, runs, warmup)
        torch.cuda.reset_peak_memory_stats(dev)
        fwd_bwd = median_ms_torch(forward_backward, sync, runs, warmup)
        results[name] = {"forward_ms": fwd, "forward_backward_ms": fwd_bwd,
                         "peak_mem_mib": torch.cuda.max_memory_allocated(dev) / 2**20}
    return results


def median_ms_torch(fn, sync, runs, warmup):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        sync(None)
        t0 = time.perf_counter()
        fn()
        sync(None)
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 500_000, 1_000_000])
    parser.add_argument("--width", type=int, default=1200)
    parser.add_argument("--height", type=int, default=680)
    parser.add_argument("--focal", type=float, default=600.0)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--max-keys", type=int, default=None,
                        help="fixed tile-key capacity (no host sync per frame); default sizes it per frame")
    parser.add_argument("--tile", type=int, help="warpgs' tile edge in pixels (default: the device's, see Rasterizer)")
    parser.add_argument("--gsplat", action="store_true", help="also time gsplat's rasterization_2dgs and rasterization")
    parser.add_argument("--out", default=None, help="JSON file for the results")
    args = parser.parse_args(argv)

    init_warp()
    K = np.array([[args.focal, 0, (args.width - 1) / 2], [0, args.focal, (args.height - 1) / 2], [0, 0, 1.0]])
    rows = []
    for n in args.sizes:
        scene = room_surfels(n, K, args.width, args.height)
        row = {"surfels": n, "width": args.width, "height": args.height, "device": str(wp.get_device(args.device)),
               "warpgs": bench_warpgs(scene, K, args.width, args.height, args.device, args.runs, args.warmup,
                                      args.max_keys, args.tile)}
        if args.gsplat:
            row["gsplat"] = bench_gsplat(scene, K, args.width, args.height, args.device, args.runs, args.warmup)
        rows.append(row)
        print_row(row)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=2)


def print_row(row):
    w = row["warpgs"]
    mem = f"{w['peak_mem_mib']:.0f} MiB" if w["peak_mem_mib"] is not None else "n/a"
    print(f"{row['surfels']:>9,d} surfels {row['width']}x{row['height']} on {row['device']}: "
          f"forward {w['forward_ms']:.2f} ms (with counts {w['forward_counts_ms']:.2f}), "
          f"forward+backward {w['forward_backward_ms']:.2f} ms, keys {w['tile_keys']}, peak {mem}, "
          f"depth coverage {w['depth_coverage']:.0%}")
    for name, g in row.get("gsplat", {}).items():
        print(f"{'':>9} gsplat {name}: forward {g['forward_ms']:.2f} ms (ratio warpgs/gsplat "
              f"{w['forward_ms'] / g['forward_ms']:.2f}), forward+backward {g['forward_backward_ms']:.2f} ms "
              f"(ratio {w['forward_backward_ms'] / g['forward_backward_ms']:.2f}), peak {g['peak_mem_mib']:.0f} MiB")


if __name__ == "__main__":
    main()
