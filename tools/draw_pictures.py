"""Draw the pictures of a finished run from its output folder: the shaded mesh and, with a ground truth,
the mesh coloured by its distance to it (colour bar in cm), as one PNG.

    python tools/draw_pictures.py out/room --scene room             # ground truth of a built-in scene
    python tools/draw_pictures.py out/replica_room0 --ground-truth data/Replica/room0_mesh.ply --out room0.png

Reads `mesh.ply` in the folder; writes `<folder>/pictures.png` unless --out says otherwise (the run's own
summary.png, which also shows the last input frame beside its surfel render, stays untouched).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def load_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices Vx3 float64 metres, faces Fx3 int64) of a .ply/.obj file; DataError if unreadable."""
    import trimesh

    from warpgs.errors import DataError

    if not path.is_file():
        raise DataError(f"{path}: no such mesh file")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as err:  # noqa: BLE001 - trimesh raises many types for unreadable files
        raise DataError(f"{path}: cannot read the mesh: {err}") from err
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def ground_truth(args) -> tuple[np.ndarray, np.ndarray] | None:
    if args.scene:
        from warpgs.errors import ConfigError
        from warpgs.scenes import get_scene, scene_names

        if args.scene not in scene_names():
            raise ConfigError("command line", "--scene",
                              f"got {args.scene!r}, expected one of {', '.join(scene_names())}")
        scene = get_scene(args.scene)
        return scene.vertices, scene.faces
    if args.ground_truth:
        return load_mesh(Path(args.ground_truth))
    return None


def main(argv=None) -> int:
    from warpgs.errors import WarpgsError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", help="output folder of a run (holds mesh.ply)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--scene", help="built-in synthetic scene whose mesh is the ground truth (e.g. room)")
    source.add_argument("--ground-truth", help="ground-truth mesh file (.ply/.obj, metres, same world frame)")
    p.add_argument("--out", help="PNG to write (default: <folder>/pictures.png)")
    p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("WIDTH", "HEIGHT"),
                   help="pixels of each mesh picture")
    p.add_argument("--up", choices=("Z", "Y"), default="Z", help="the world's up axis")
    p.add_argument("--device", default="cpu", help="Warp device for the distance queries")
    args = p.parse_args(argv)
    try:
        from warpgs.io.pictures import write_summary_png

        folder = Path(args.folder)
        vertices, faces = load_mesh(folder / "mesh.ply")
        out = Path(args.out) if args.out else folder / "pictures.png"
        written = write_summary_png(out, vertices, faces, ground_truth=ground_truth(args), size=tuple(args.size),
                                    up=(0, 0, 1) if args.up == "Z" else (0, 1, 0), device=args.device,
                                    title=f"{folder.name}: {len(faces)} triangles")
    except WarpgsError as err:
        print(f"pictures: error: {err}", file=sys.stderr)
        return err.exit_code
    print(f"wrote {written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
