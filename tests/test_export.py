"""PLY/OBJ mesh export and the Gaussian splat PLY, checked by reading the files back independently."""

import numpy as np
import pytest
import trimesh

from warpgs.arrays import SurfelCloud
from warpgs.errors import ConfigError, DataError
from warpgs.io.export import SH_C0, read_surfels_ply, write_mesh, write_surfels_ply


def _tetrahedron():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32) * 0.5
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)  # outward, counter-clockwise
    normals = vertices - vertices.mean(axis=0)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    colors = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.25, 0.75]], np.float32)
    return vertices, faces, normals, colors


def random_surfels(count: int, seed: int) -> SurfelCloud:
    """Surfels with asymmetric rotations, distinct scales per axis and colours spread over [0, 1]."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    scales = np.stack([rng.uniform(0.01, 0.05, count), rng.uniform(0.001, 0.009, count),
                       np.full(count, 1e-6)], axis=1)
    return SurfelCloud(positions=rng.uniform(-2, 2, (count, 3)).astype(np.float32),
                       rotations=q.astype(np.float32), scales=scales.astype(np.float32),
                       opacities=rng.uniform(0.05, 0.95, count).astype(np.float32),
                       colors=rng.uniform(0, 1, (count, 3)).astype(np.float32))


def _normals_in_file(path):
    """The vertex normals stored in the file, from trimesh's format loaders (a loaded Trimesh may
    recompute them from the faces)."""
    with open(path, "rb") as f:
        if path.suffix == ".ply":
            return trimesh.exchange.ply.load_ply(f)["vertex_normals"]
        (geometry,) = trimesh.exchange.obj.load_obj(f)["geometry"].values()
        return geometry["vertex_normals"]


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_round_trip_through_trimesh(tmp_path, suffix):
    vertices, faces, normals, colors = _tetrahedron()
    path = write_mesh(tmp_path / f"mesh{suffix}", vertices, faces, normals, colors)
    loaded = trimesh.load(path, process=False, force="mesh")
    np.testing.assert_allclose(loaded.vertices, vertices, atol=1e-6)
    np.testing.assert_array_equal(loaded.faces, faces)
    np.testing.assert_allclose(_normals_in_file(path), normals, atol=1e-6)
    np.testing.assert_array_equal(loaded.visual.vertex_colors[:, :3], np.round(colors * 255).astype(np.uint8))
    assert [p.name for p in tmp_path.iterdir()] == [f"mesh{suffix}"]  # no temporary file left behind


def test_ply_stores_uint8_rgba_vertex_colours(tmp_path):
    vertices, faces, _, colors = _tetrahedron()
    path = write_mesh(tmp_path / "mesh.ply", vertices, faces, colors=colors)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian" in header
    for channel in ("red", "green", "blue", "alpha"):
        assert f"property uchar {channel}" in header


def test_mesh_rejects_bad_input(tmp_path):
    vertices, faces, _, _ = _tetrahedron()
    with pytest.raises(ConfigError, match=".stl"):
        write_mesh(tmp_path / "mesh.stl", vertices, faces)
    with pytest.raises(DataError, match="face indices"):
        write_mesh(tmp_path / "mesh.ply", vertices, faces + 1)
    with pytest.raises(DataError, match="colors"):
        write_mesh(tmp_path / "mesh.ply", vertices, faces, colors=np.zeros((3, 3)))


def _read_ply_columns(path):
    """An independent reader for the splat PLY: header lines, then float32 rows."""
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    names = [line.split()[2] for line in head.decode().splitlines() if line.startswith("property float")]
    return names, np.frombuffer(body, "<f4").reshape(-1, len(names))


def test_surfel_ply_layout_follows_3dgs(tmp_path):
    cloud = random_surfels(7, seed=1)
    names, rows = _read_ply_columns(write_surfels_ply(tmp_path / "surfels.ply", cloud))
    assert names == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                     "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    column = {name: rows[:, i] for i, name in enumerate(names)}
    np.testing.assert_allclose(1 / (1 + np.exp(-column["opacity"])), cloud.opacities, atol=1e-6)
    np.testing.assert_allclose(np.exp(column["scale_1"]), cloud.scales[:, 1], rtol=1e-5)
    np.testing.assert_allclose(column["rot_0"], cloud.rotations[:, 3])  # w first
    np.testing.assert_allclose(column["rot_1"], cloud.rotations[:, 0])
    np.testing.assert_allclose(0.5 + SH_C0 * column["f_dc_2"], cloud.colors[:, 2], atol=1e-6)
    np.testing.assert_allclose(rows[:, 3:6], cloud.normals(), atol=1e-6)


def test_surfel_ply_round_trip(tmp_path):
    cloud = random_surfels(50, seed=2)
    back = read_surfels_ply(write_surfels_ply(tmp_path / "surfels.ply", cloud))
    for field in ("positions", "rotations", "scales", "opacities", "colors"):
        np.testing.assert_allclose(getattr(back, field), getattr(cloud, field), rtol=1e-5, atol=1e-6,
                                   err_msg=field)


def test_surfel_ply_rejects_other_files(tmp_path):
    vertices, faces, _, _ = _tetrahedron()
    with pytest.raises(DataError, match="missing vertex properties"):
        read_surfels_ply(write_mesh(tmp_path / "mesh.ply", vertices, faces))
    (tmp_path / "text.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(DataError, match="binary only"):
        read_surfels_ply(tmp_path / "text.ply")


def view_dependent(cloud: SurfelCloud, seed: int) -> SurfelCloud:
    """The cloud with random degree-1 colour coefficients."""
    rest = np.random.default_rng(seed).normal(0.0, 0.3, (len(cloud), 3, 3)).astype(np.float32)
    return SurfelCloud(cloud.positions, cloud.rotations, cloud.scales, cloud.opacities, cloud.colors, rest)


def test_view_dependent_surfels_write_3dgs_f_rest_and_read_back(tmp_path):
    """f_rest_0..8 between f_dc and opacity, channel by channel (f_rest_{3c+k} = coefficient k of channel c);
    a degree-0 cloud writes none and reads back without coefficients."""
    cloud = view_dependent(random_surfels(9, seed=3), seed=4)
    path = write_surfels_ply(tmp_path / "surfels.ply", cloud)
    names, rows = _read_ply_columns(path)
    assert names[6:19] == ["f_dc_0", "f_dc_1", "f_dc_2", *(f"f_rest_{i}" for i in range(9)), "opacity"]
    for c in range(3):
        for k in range(3):
            np.testing.assert_array_equal(rows[:, names.index(f"f_rest_{3 * c + k}")], cloud.sh_rest[:, k, c])
    back = read_surfels_ply(path)
    np.testing.assert_array_equal(back.sh_rest, cloud.sh_rest)
    np.testing.assert_allclose(back.colors, cloud.colors, atol=1e-6)
    assert read_surfels_ply(write_surfels_ply(tmp_path / "plain.ply", random_surfels(4, seed=5))).sh_rest is None


def test_a_degree_3_splat_file_reads_its_degree_1_part(tmp_path):
    """A 3D Gaussian splatting file of degree 3 (15 coefficients a channel): the first three of each channel."""
    cloud = random_surfels(5, seed=6)
    names, rows = _read_ply_columns(write_surfels_ply(tmp_path / "plain.ply", cloud))
    rest = np.random.default_rng(7).normal(size=(5, 45)).astype("<f4")
    names = names[:9] + [f"f_rest_{i}" for i in range(45)] + names[9:]
    rows = np.concatenate([rows[:, :9], rest, rows[:, 9:]], axis=1).astype("<f4")
    header = ["ply", "format binary_little_endian 1.0", "element vertex 5"]
    header += [f"property float {name}" for name in names] + ["end_header", ""]
    (tmp_path / "deg3.ply").write_bytes("\n".join(header).encode() + rows.tobytes())
    back = read_surfels_ply(tmp_path / "deg3.ply")
    for c in range(3):
        np.testing.assert_array_equal(back.sh_rest[:, :, c], rest[:, 15 * c:15 * c + 3])
