"""Reconstruct a built-in synthetic room, then drop rigid spheres onto the reconstructed mesh.

    python examples/drop_bodies.py --device cuda:0
    python examples/drop_bodies.py --device cpu --frames 5 --width 64 --iterations 10   # a quick CPU run

The reconstruction is the embeddable API (warpgs.Reconstructor); the mesh it returns is a wp.Mesh that the
simulation queries for contacts. Bodies are dropped only where the reconstructed mesh holds a flat, level
floor patch at least a sphere wide (found by ray casts from above), so every one has seen floor under it.
The simulation is Newton's when `newton` is importable (`--engine newton`), else a small explicit Warp
integrator (`--engine warp`): semi-implicit Euler under gravity, contact by projecting each sphere out of
the mesh along the direction to its closest mesh point (wp.mesh_query_point_no_sign), with restitution on
impact and Coulomb friction on the tangential velocity, so the spheres come to rest.

Writes `bodies.usda` into --out: the reconstructed mesh (/World/ReconstructedMesh) and one UsdGeom.Sphere per
body (/World/Bodies/body_<i>) with a translation time-sampled at --fps, and prints the final resting heights
(centre minus radius) next to the floor height. Lengths in metres, times in seconds; the room's floor is z = 0.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import os
import sys
from pathlib import Path

import numpy as np
import warp as wp

import warpgs

GRAVITY = 9.81  # m/s^2, along -z (the synthetic rooms are Z up)
FLOOR_HEIGHT = 0.0  # metres: the synthetic rooms' floor (warpgs.scenes.rooms)
# A floor patch qualifies when its ray hits lie within this of each other and of the floor's level band,
# and face upwards within this cosine.
PATCH_FLATNESS = 0.005
FLOOR_BAND = 0.05
LEVEL_COS = 0.95
RING_RAYS = 12  # rays on a circle of one sphere radius around each candidate drop site


@wp.kernel(enable_backward=False)
def cast_down(mesh: wp.uint64, starts: wp.array(dtype=wp.vec3), max_t: float,
              hit_z: wp.array(dtype=float), normal_z: wp.array(dtype=float)):
    """Height of the first mesh hit straight below each start point (nan where none) and the z component
    of the hit face's normal, oriented against the ray."""
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, starts[i], wp.vec3(0.0, 0.0, -1.0), max_t)
    if q.result:
        hit_z[i] = starts[i][2] - q.t
        normal_z[i] = wp.abs(q.normal[2])
    else:
        hit_z[i] = wp.nan
        normal_z[i] = 0.0


@wp.kernel(enable_backward=False)
def integrate_spheres(mesh: wp.uint64, radius: float, gravity: wp.vec3, dt: float, restitution: float,
                      friction: float, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3)):
    """One semi-implicit Euler step of free spheres (positions x, velocities v) against a static mesh.

    A sphere closer to the mesh than its radius is moved out along the direction from its closest mesh point;
    the approaching normal velocity is reversed times `restitution` (only for impacts faster than gravity
    gives in one step, so resting contact stays at rest) and the tangential velocity loses `friction` times
    the normal velocity change (Coulomb), stopping at zero."""
    i = wp.tid()
    vel = v[i] + gravity * dt
    p = x[i] + vel * dt
    q = wp.mesh_query_point_no_sign(mesh, p, radius)
    if q.result:
        away = p - wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        dist = wp.length(away)
        if dist > 1.0e-9 and dist < radius:
            n = away / dist
            p = p + n * (radius - dist)
            vn = wp.dot(vel, n)
            if vn < 0.0:
                bounce = float(0.0)
                if -vn > 2.0 * wp.length(gravity) * dt:
                    bounce = restitution
                dvn = -(1.0 + bounce) * vn
                vt = vel - vn * n
                speed_t = wp.length(vt)
                keep = float(0.0)
                if speed_t > 1.0e-9:
                    keep = wp.max(0.0, 1.0 - friction * dvn / speed_t)
                vel = vt * keep - bounce * vn * n
    x[i] = p
    v[i] = vel


def reconstruct(args) -> warpgs.Reconstructor:
    """Map frames first_frame .. first_frame + frames - 1 of the built-in scene at --width (the default
    camera's field of view, 4:3)."""
    width = args.width
    height = width * 3 // 4
    focal = 130.0 * width / 160.0  # the default 160x120 camera, scaled
    cfg = warpgs.config_from_dict({
        "source": {"type": "synthetic", "scene": args.scene, "max_frames": args.first_frame + args.frames,
                   "intrinsics": {"width": width, "height": height, "fx": focal, "fy": focal,
                                  "cx": (width - 1) / 2, "cy": (height - 1) / 2}},
        "mapping": {"iterations": args.iterations},
    }, "drop_bodies options")
    rec = warpgs.Reconstructor(cfg, device=args.device)
    # The trajectory starts looking across the room; from its 12th frame it pitches down at the floor.
    for frame in itertools.islice(warpgs.open_source(cfg.source, device=rec.device), args.first_frame, None):
        rec.step(frame)
    return rec


def floor_sites(mesh: wp.Mesh, radius: float, count: int, top: float) -> tuple[np.ndarray, np.ndarray]:
    """Up to `count` drop sites (x, y) on level floor patches of the mesh, spread out by farthest-point
    choice and at least three radii apart, and the mesh floor height under each. A site qualifies when
    the ray from height `top` down through its centre and the RING_RAYS rays on a circle of `radius` around
    it all hit upward faces within PATCH_FLATNESS of each other, in the floor's band."""
    points = mesh.points.numpy()
    lo, hi = points[:, :2].min(axis=0) + radius, points[:, :2].max(axis=0) - radius
    step = radius
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step), indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel()], axis=1)
    angles = np.linspace(0.0, 2.0 * np.pi, RING_RAYS, endpoint=False)
    offsets = np.concatenate([[[0.0, 0.0]], radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)])
    xy = (centres[:, None, :] + offsets[None]).reshape(-1, 2)
    starts = np.concatenate([xy, np.full((len(xy), 1), top)], axis=1).astype(np.float32)
    hit_z = wp.empty(len(starts), dtype=float, device=mesh.device)
    normal_z = wp.empty(len(starts), dtype=float, device=mesh.device)
    wp.launch(cast_down, dim=len(starts), device=mesh.device,
              inputs=[mesh.id, wp.array(starts, dtype=wp.vec3, device=mesh.device), 10.0 * top, hit_z, normal_z])
    z = hit_z.numpy().reshape(len(centres), -1)
    nz = normal_z.numpy().reshape(len(centres), -1)
    with np.errstate(invalid="ignore"):  # nan (no hit) fails every comparison
        ok = np.all(nz > LEVEL_COS, axis=1) & np.all(np.abs(z - FLOOR_HEIGHT) < FLOOR_BAND, axis=1)
        ok &= np.all(np.abs(z - z[:, :1]) < PATCH_FLATNESS, axis=1)
    candidates, heights = centres[ok], z[ok, 0]
    chosen: list[int] = []
    if len(candidates):
        chosen.append(int(np.argmin(np.linalg.norm(candidates - candidates.mean(axis=0), axis=1))))
        gap = np.linalg.norm(candidates - candidates[chosen[0]], axis=1)
        while len(chosen) < count and gap.max() >= 3.0 * radius:
            chosen.append(int(np.argmax(gap)))
            gap = np.minimum(gap, np.linalg.norm(candidates - candidates[chosen[-1]], axis=1))
    return candidates[chosen], heights[chosen]


def simulate_warp(mesh: wp.Mesh, start: np.ndarray, radius: float, args) -> np.ndarray:
    """Positions (frames + 1, N, 3) of spheres dropped from rest at `start`, sampled at --fps."""
    device = mesh.device
    x = wp.array(start.astype(np.float32), dtype=wp.vec3, device=device)
    v = wp.zeros(len(start), dtype=wp.vec3, device=device)
    dt = 1.0 / (args.fps * args.substeps)
    step = wp.launch(integrate_spheres, dim=len(start), device=device, record_cmd=True,
                     inputs=[mesh.id, radius, wp.vec3(0.0, 0.0, -GRAVITY), dt, args.restitution, args.friction, x, v])
    path = [start.astype(np.float32)]
    for _ in range(round(args.seconds * args.fps)):
        for _ in range(args.substeps):
            step.launch()
        path.append(x.numpy().copy())
    return np.stack(path)


def simulate_newton(mesh: wp.Mesh, start: np.ndarray, radius: float, args) -> np.ndarray:
    """As simulate_warp, with Newton's XPBD solver and the reconstructed mesh as a static collision shape."""
    import newton

    builder = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=-GRAVITY)
    builder.add_shape_mesh(body=-1, mesh=newton.Mesh(mesh.points.numpy(), mesh.indices.numpy()))
    for centre in start:
        body = builder.add_body(xform=wp.transform(wp.vec3(*map(float, centre)), wp.quat_identity()))
        builder.add_shape_sphere(body, radius=radius)
    model = builder.finalize(device=mesh.device)
    solver = newton.solvers.SolverXPBD(model, iterations=10)
    state, next_state, control = model.state(), model.state(), model.control()
    dt = 1.0 / (args.fps * args.substeps)
    path = [start.astype(np.float32)]
    for _ in range(round(args.seconds * args.fps)):
        for _ in range(args.substeps):
            state.clear_forces()
            contacts = model.collide(state)
            solver.step(state, next_state, control, contacts, dt)
            state, next_state = next_state, state
        path.append(state.body_q.numpy()[:, :3].astype(np.float32))
    return np.stack(path)


def write_stage(path: Path, rec: warpgs.Reconstructor, trajectory: np.ndarray, radius: float, fps: float) -> Path:
    """bodies.usda: the reconstructed mesh and the spheres' time-sampled translations (time code = frame)."""
    from pxr import Gf, Usd, UsdGeom, Vt

    vertices, faces, _, colors = rec.store.finished_mesh().arrays()  # the surface the bodies collided with
    stage = Usd.Stage.CreateInMemory(path.name)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(len(trajectory) - 1)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/World/ReconstructedMesh")
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(vertices, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, np.int32).ravel()))
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(
        Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(colors[:, :3], np.float32)))
    UsdGeom.Scope.Define(stage, "/World/Bodies")
    for i in range(trajectory.shape[1]):
        sphere = UsdGeom.Sphere.Define(stage, f"/World/Bodies/body_{i}")
        sphere.CreateRadiusAttr(float(radius))
        sphere.CreateExtentAttr([Gf.Vec3f(-radius), Gf.Vec3f(radius)])
        translate = sphere.AddTranslateOp()
        for frame, position in enumerate(trajectory[:, i]):
            translate.Set(Gf.Vec3d(*map(float, position)), Usd.TimeCode(frame))
    # Write beside the target and rename, so a reader never sees half a file.
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    stage.GetRootLayer().Export(str(tmp))
    os.replace(tmp, path)
    return path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")
    p.add_argument("--scene", default="room", help="built-in synthetic scene (floor at z = 0)")
    p.add_argument("--frames", type=int, default=8, help="frames to reconstruct")
    p.add_argument("--first-frame", type=int, default=12,
                   help="first frame of the trajectory (the floor comes into view)")
    p.add_argument("--width", type=int, default=160, help="image width in pixels (height: 3/4 of it)")
    p.add_argument("--iterations", type=int, default=50, help="mapping iterations per frame")
    p.add_argument("--bodies", type=int, default=4, help="number of spheres")
    p.add_argument("--radius", type=float, default=0.05, help="sphere radius, metres")
    p.add_argument("--drop-height", type=float, default=0.4, help="height of the sphere centres at release, metres")
    p.add_argument("--seconds", type=float, default=2.0, help="simulated time, seconds")
    p.add_argument("--fps", type=float, default=60.0, help="USD time samples per second")
    p.add_argument("--substeps", type=int, default=10, help="integration steps per sample")
    p.add_argument("--restitution", type=float, default=0.3, help="normal velocity kept on impact, in [0, 1]")
    p.add_argument("--friction", type=float, default=0.5, help="Coulomb friction coefficient")
    p.add_argument("--engine", choices=("auto", "warp", "newton"), default="auto",
                   help="simulation: newton if importable (auto), or the plain Warp integrator")
    p.add_argument("--out", default="out/drop_bodies", help="output folder for bodies.usda")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    engine = args.engine
    if engine == "auto":
        engine = "newton" if importlib.util.find_spec("newton") is not None else "warp"
    rec = reconstruct(args)
    mesh = rec.mesh()
    if mesh.points.shape[0] == 0:
        print("drop_bodies: the reconstruction has no mesh; map more frames or pixels", file=sys.stderr)
        return 1
    sites, floor_below = floor_sites(mesh, args.radius, args.bodies, args.drop_height)
    if len(sites) == 0:
        print("drop_bodies: no level floor patch a sphere wide in the mesh; map more frames", file=sys.stderr)
        return 1
    start = np.concatenate([sites, (floor_below + args.drop_height)[:, None]], axis=1)
    simulate = simulate_newton if engine == "newton" else simulate_warp
    trajectory = simulate(mesh, start, args.radius, args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stage = write_stage(out / "bodies.usda", rec, trajectory, args.radius, args.fps)
    counts = rec.counts()
    print(f"reconstructed {rec.frames} frames: {counts['surfels']} surfels, {counts['triangles']} triangles; "
          f"simulated {len(sites)} spheres of radius {args.radius} m for {args.seconds} s with {engine}")
    print(f"floor height: {FLOOR_HEIGHT:.4f} m (scene)")
    final = trajectory[-1]
    speed = np.linalg.norm(trajectory[-1] - trajectory[-2], axis=1) * args.fps
    for i, (position, below) in enumerate(zip(final, floor_below)):
        rest = position[2] - args.radius
        print(f"body {i}: xy ({position[0]:+.3f}, {position[1]:+.3f}) m, final height {rest:+.4f} m "
              f"(error {rest - FLOOR_HEIGHT:+.4f} m; mesh floor below {below:+.4f} m), speed {speed[i]:.4f} m/s")
    print(f"wrote {stage}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
