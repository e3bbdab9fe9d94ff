"""Single-file exports: meshes as PLY/OBJ through trimesh, surfels in the 3D Gaussian splatting PLY layout.

Every file is written under a temporary name in its destination folder and then renamed over the
final name, so a reader never sees a half-written file.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from warpgs.arrays import SurfelCloud
from warpgs.errors import ConfigError, DataError, WarpgsError

__all__ = [
    "SH_C0",
    "checked_mesh",
    "checked_surfels",
    "rgb_from_sh_dc",
    "sh_dc_from_rgb",
    "write_atomically",
    "temporary_path",
    "remove_temporaries",
    "write_mesh",
    "write_surfels_ply",
    "read_surfels_ply",
]

SH_C0 = 0.28209479177387814
"""Real spherical harmonic Y_0^0 = 1 / (2 sqrt(pi)). Following 3DGS, a degree-0 coefficient c stands
for the colour rgb = 0.5 + SH_C0 * c, so c = 0 is mid grey."""

# Opacities are stored as logits in the splat PLY; clamping keeps 0 and 1 finite.
_OPACITY_EPS = 1e-6
# Scale of the flat axis when a file (e.g. a 2D Gaussian splatting PLY) stores only two scales, metres.
_FLAT_SCALE = 1e-6

_SPLAT_FIELDS = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
                 + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def sh_dc_from_rgb(rgb: np.ndarray) -> np.ndarray:
    """Nx3 colours in [0, 1] -> Nx3 float32 degree-0 SH coefficients (see SH_C0)."""
    return ((np.asarray(rgb, np.float64) - 0.5) / SH_C0).astype(np.float32)


def rgb_from_sh_dc(dc: np.ndarray) -> np.ndarray:
    """Inverse of sh_dc_from_rgb (no clamping: the exact colour that was written)."""
    return (np.asarray(dc, np.float64) * SH_C0 + 0.5).astype(np.float32)


def temporary_path(path: Path) -> Path:
    """Where `path` is written before it is renamed over the final name: the same folder and the same extension
    (USD picks the file format by it), under a hidden name of this process that no reader looks for."""
    path = Path(path)
    return path.with_name(f".tmp{os.getpid()}_{path.name}")


def remove_temporaries(folder: Path) -> list[Path]:
    """Delete the temporary files (temporary_path) that a process killed while writing left in `folder` and the
    folders directly in it (an output folder's layers/ and spill/), which no other process may be writing to;
    returns the files deleted."""
    folders = [Path(folder), *(p for p in Path(folder).iterdir() if p.is_dir())] if Path(folder).is_dir() else []
    left = [p for f in folders for p in f.glob(".tmp*_*") if re.fullmatch(r"\.tmp\d+_.+", p.name) and p.is_file()]
    for p in left:
        p.unlink(missing_ok=True)
    return left


def write_atomically(path: Path, data: bytes) -> None:
    """Write bytes to path through a temporary file in the same folder and os.replace."""
    tmp = temporary_path(path)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise WarpgsError(f"{path}: cannot write: {err.strerror or err}") from err


def _column_block(array, name: str, count: int | None, width: int, dtype, where: str) -> np.ndarray:
    """array as a contiguous (count, width) block of dtype (count None: any), or DataError."""
    a = np.ascontiguousarray(array, dtype=dtype)
    expected = (count, width) if width else (count,)
    if a.ndim != len(expected) or (width and a.shape[1] != width) or (count is not None and a.shape[0] != count):
        shape = "Nx%d" % width if width else "N"
        raise DataError(f"{where}: {name} must be {shape} with N = {count}, got shape {a.shape}")
    return a


def checked_surfels(cloud: SurfelCloud, where: str) -> SurfelCloud:
    """The cloud with contiguous float32 fields of consistent shapes; DataError naming `where` otherwise."""
    n = int(np.shape(cloud.positions)[0]) if np.ndim(cloud.positions) == 2 else -1
    if n < 0:
        raise DataError(f"{where}: positions must be Nx3, got shape {np.shape(cloud.positions)}")
    fields = [_column_block(getattr(cloud, name), name, n, width, np.float32, where)
              for name, width in (("positions", 3), ("rotations", 4), ("scales", 3), ("opacities", 0), ("colors", 3))]
    rest = None
    if cloud.sh_rest is not None:
        rest = np.ascontiguousarray(cloud.sh_rest, dtype=np.float32)
        if rest.shape != (n, 3, 3):
            raise DataError(f"{where}: sh_rest must be Nx3x3 with N = {n}, got shape {rest.shape}")
    return SurfelCloud(*fields, rest)


def checked_mesh(vertices, faces, normals, colors, where: str):
    """(vertices Vx3 float32, faces Fx3 int32 with indices in range, normals Vx3 float32 or None,
    colors Vx3/Vx4 or None), as contiguous arrays; DataError naming `where` otherwise."""
    v = _column_block(vertices, "vertices", None, 3, np.float32, where)
    f = _column_block(faces, "faces", None, 3, np.int64, where)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise DataError(f"{where}: face indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    n = None if normals is None else _column_block(normals, "normals", len(v), 3, np.float32, where)
    c = None
    if colors is not None:
        c = np.asarray(colors)
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4):
            raise DataError(f"{where}: colors must be Vx3 or Vx4 with V = {len(v)}, got shape {c.shape}")
    return v, f.astype(np.int32), n, c


def _rgba8(colors: np.ndarray) -> np.ndarray:
    """Vx3/Vx4 colours, floats in [0, 1] or uint8, -> Vx4 uint8 RGBA (opaque when no alpha is given)."""
    if colors.dtype != np.uint8:
        colors = np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)
    if colors.shape[1] == 3:
        colors = np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], axis=1)
    return colors


def write_mesh(path, vertices, faces, normals=None, colors=None) -> Path:
    """Write a triangle mesh to a .ply (binary, vertex colours as uint8 RGBA) or .obj file.

    vertices: Vx3 metres. faces: Fx3 vertex indices, counter-clockwise seen from the outside.
    normals: optional Vx3 unit vertex normals. colors: optional Vx3/Vx4 floats in [0, 1] or uint8.
    Returns the path written.
    """
    import trimesh

    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in ("ply", "obj"):
        raise ConfigError(str(path), "", "mesh files must end in .ply or .obj")
    v, f, n, c = checked_mesh(vertices, faces, normals, colors, str(path))
    if len(v) == 0:
        n = c = None  # trimesh cannot derive per-vertex data of an empty mesh; the file is still valid
    mesh = trimesh.Trimesh(vertices=v, faces=f, vertex_normals=n,
                           vertex_colors=None if c is None else _rgba8(c), process=False)
    if kind == "ply":
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=n is not None)
    else:
        data = trimesh.exchange.obj.export_obj(mesh, include_normals=n is not None, include_color=c is not None,
                                               include_texture=False).encode()
    write_atomically(path, data)
    return path


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), _OPACITY_EPS, 1.0 - _OPACITY_EPS)
    return np.log(p) - np.log1p(-p)


def write_surfels_ply(path, cloud: SurfelCloud) -> Path:
    """Write surfels as a binary little-endian PLY in the layout of 3D Gaussian splatting viewers:
    x y z nx ny nz f_dc_0..2 [f_rest_0..8] opacity scale_0..2 rot_0..3, all float32, with opacity as a logit
    (clamped to [1e-6, 1 - 1e-6]), scales as natural logs of the standard deviations in metres,
    rot as a (w, x, y, z) quaternion, f_dc as degree-0 SH coefficients (see SH_C0) and, for view-dependent
    colours, f_rest as the degree-1 ones channel by channel (f_rest_{3 c + k} = sh_rest[:, k, c], 3DGS's order)."""
    path = Path(path)
    cloud = checked_surfels(cloud, str(path))
    if len(cloud) and cloud.scales.min() <= 0:
        raise DataError(f"{path}: surfel scales must be positive, got {cloud.scales.min()}")
    rest = [] if cloud.sh_rest is None else [cloud.sh_rest.transpose(0, 2, 1).reshape(-1, 9)]
    columns = np.concatenate([
        cloud.positions.astype(np.float64), cloud.normals().astype(np.float64), sh_dc_from_rgb(cloud.colors),
        *rest, _logit(cloud.opacities)[:, None], np.log(cloud.scales.astype(np.float64)),
        cloud.rotations[:, [3, 0, 1, 2]],  # (x, y, z, w) -> the file's (w, x, y, z)
    ], axis=1).astype("<f4")
    names = _SPLAT_FIELDS[:9] + [f"f_rest_{i}" for i in range(9 if rest else 0)] + _SPLAT_FIELDS[9:]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(cloud)}"]
    header += [f"property float {name}" for name in names] + ["end_header", ""]
    write_atomically(path, "\n".join(header).encode("ascii") + columns.tobytes())
    return path


def _read_ply_vertices(path: Path) -> np.ndarray:
    """The vertex element of a binary PLY as a structured array (other elements must follow it)."""
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DataError(f"{path}: cannot read: {err.strerror or err}") from err
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise DataError(f"{path}: not a PLY file")
    body_start = raw.index(b"\n", end) + 1
    lines = [line.split() for line in raw[:end].decode("ascii", "replace").splitlines()]
    byte_order, count, fields, element = None, None, [], None
    for words in lines:
        if words[:1] == ["format"]:
            byte_order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(words[1])
            if byte_order is None:
                raise DataError(f"{path}: PLY format {words[1]} is not supported (binary only)")
        elif words[:1] == ["element"]:
            if element == "vertex":
                break  # elements after the vertices do not shift them
            element = words[1]
            if element != "vertex":
                raise DataError(f"{path}: element '{element}' before the vertices is not supported")
            count = int(words[2])
        elif words[:1] == ["property"] and element == "vertex":
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                raise DataError(f"{path}: vertex property '{' '.join(words[1:])}' is not supported")
            fields.append((words[2], byte_order + _PLY_TYPES[words[1]]))
    if byte_order is None or count is None:
        raise DataError(f"{path}: PLY header lacks a format or vertex element")
    dtype = np.dtype(fields)
    if len(raw) - body_start < count * dtype.itemsize:
        raise DataError(f"{path}: file ends before its {count} vertices")
    return np.frombuffer(raw, dtype=dtype, count=count, offset=body_start)


def read_surfels_ply(path) -> SurfelCloud:
    """Read a 3D (or 2D) Gaussian splatting PLY back into a SurfelCloud, inverting write_surfels_ply.
    Quaternions are normalized; a file with only scale_0 and scale_1 gets a flat third axis of 1e-6 m; of
    spherical harmonics above degree 1 (f_rest of 3 x 8 or 3 x 15 coefficients) the degree-1 part is kept."""
    path = Path(path)
    v = _read_ply_vertices(path)
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1"] + \
               [f"rot_{i}" for i in range(4)]
    missing = [name for name in required if name not in v.dtype.names]
    if missing:
        raise DataError(f"{path}: not a Gaussian splat PLY, missing vertex properties {missing}")

    def cols(*names):
        return np.stack([v[name].astype(np.float64) for name in names], axis=1)

    scales = np.exp(cols("scale_0", "scale_1", *(["scale_2"] if "scale_2" in v.dtype.names else [])))
    if scales.shape[1] == 2:
        scales = np.concatenate([scales, np.full((len(v), 1), _FLAT_SCALE)], axis=1)
    wxyz = cols("rot_0", "rot_1", "rot_2", "rot_3")
    norm = np.linalg.norm(wxyz, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise DataError(f"{path}: zero-length rotation quaternion")
    return SurfelCloud(
        positions=cols("x", "y", "z").astype(np.float32),
        rotations=(wxyz[:, [1, 2, 3, 0]] / norm).astype(np.float32),  # the file's (w, x, y, z) -> (x, y, z, w)
        scales=scales.astype(np.float32),
        opacities=(1.0 / (1.0 + np.exp(-v["opacity"].astype(np.float64)))).astype(np.float32),
        colors=rgb_from_sh_dc(cols("f_dc_0", "f_dc_1", "f_dc_2")),
        sh_rest=_degree_one_coefficients(v, path),
    )


def _degree_one_coefficients(v: np.ndarray, path: Path) -> np.ndarray | None:
    """The Nx3x3 degree-1 part of a splat PLY's f_rest (channel by channel, per_channel coefficients each), or
    None without f_rest."""
    count = sum(name.startswith("f_rest_") for name in v.dtype.names)
    if count == 0:
        return None
    per_channel = count // 3
    if count % 3 or per_channel not in (3, 8, 15) or any(f"f_rest_{i}" not in v.dtype.names for i in range(count)):
        raise DataError(f"{path}: f_rest holds {count} coefficients, not those of SH degree 1, 2 or 3")
    rest = np.stack([np.stack([v[f"f_rest_{c * per_channel + k}"] for c in range(3)], axis=1) for k in range(3)],
                    axis=1)
    return rest.astype(np.float32)
