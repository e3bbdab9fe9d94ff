"""View-dependent colour (mapping.sh_degree): the mapper fits the degree-1 coefficients only when asked, and the
map's files carry them."""

import numpy as np
import pytest

from warpgs.config import config_from_dict
from warpgs.io.export import read_surfels_ply, write_surfels_ply
from warpgs.mapping.mapper import Mapper
from warpgs.mapping.splat import Rasterizer
from warpgs.mapping.surfels import Surfels
from warpgs.points.pointcloud import PointCloudBuilder
from warpgs.sources import open_source

W, H = 64, 48


def mapped(device, sh_degree):
    cfg = config_from_dict({
        "source": {"type": "synthetic", "scene": "room", "max_frames": 2,
                   "intrinsics": {"width": W, "height": H, "fx": 52.0, "fy": 52.0, "cx": 31.5, "cy": 23.5}},
        "mapping": {"iterations": 5, "sh_degree": sh_degree}})
    points, mapper = PointCloudBuilder(W, H, device=device), Mapper(cfg, W, H, device=device)
    for frame in open_source(cfg.source, device=device):
        mapper.step(frame, points.build(frame))
    return mapper, frame


def test_degree_0_keeps_no_coefficients(device):
    mapper, _ = mapped(device, 0)
    assert not np.any(mapper.surfels.sh_rest.numpy())
    assert "m_sh_rest" not in mapper.optimizer.state.specs  # (no moments for a parameter that never steps)
    assert mapper.surfels.to_cloud().sh_rest is None


def test_degree_1_fits_coefficients_that_the_files_and_renders_keep(device, tmp_path):
    mapper, frame = mapped(device, 1)
    cloud = mapper.surfels.to_cloud()
    assert cloud.sh_rest is not None and np.abs(cloud.sh_rest).max() > 1e-4
    back = read_surfels_ply(write_surfels_ply(tmp_path / "surfels.ply", cloud))
    raster = Rasterizer(device, W, H)
    original = raster.forward(mapper.surfels, frame.K, frame.T_wc, with_counts=False).color_image().copy()
    again = raster.forward(Surfels.from_cloud(back, device=device), frame.K, frame.T_wc, with_counts=False)
    np.testing.assert_allclose(again.color_image(), original, atol=2e-4)
    without = Surfels.from_cloud(type(cloud)(*(getattr(cloud, f) for f in
                                               ("positions", "rotations", "scales", "opacities", "colors"))),
                                 device=device)
    plain = raster.forward(without, frame.K, frame.T_wc, with_counts=False).color_image()
    assert np.abs(plain - original).max() > 1e-4  # the coefficients are part of what the render shows


@pytest.mark.parametrize("degree", [2, -1])
def test_other_degrees_are_a_named_error(degree):
    from warpgs.config import ConfigError

    with pytest.raises(ConfigError, match="mapping.sh_degree"):
        config_from_dict({"source": {"type": "synthetic"}, "mapping": {"sh_degree": degree}})
