"""A mapped surfel map written to USD and read back renders the same: PSNR > 40 dB between the two renders
from a training pose, for the ParticleField prims and for the Points fallback."""

import itertools

import numpy as np
import pytest
from conftest import DEVICES
from test_api import FLOOR_FRAMES, tiny_config

import warpgs
from warpgs.io.usd import StageWriter
from warpgs.io.usd_read import read_surfels
from warpgs.mapping.splat import Rasterizer
from warpgs.mapping.surfels import Surfels

MIN_PSNR_DB = 40.0


@pytest.fixture(scope="module", params=DEVICES)
def mapped(request):
    """(device, surfel cloud, training frames) of a short tiny run."""
    cfg = tiny_config(request.param, frames=FLOOR_FRAMES.start + 3)
    rec = warpgs.Reconstructor(cfg, device=request.param)
    frames = list(itertools.islice(warpgs.open_source(cfg.source, device=request.param), FLOOR_FRAMES.start, None))
    for frame in frames:
        rec.step(frame)
    return request.param, rec.surfels(), frames


def render(cloud, frame, device, lowpass) -> tuple[np.ndarray, np.ndarray]:
    """(rgb HxWx3, alpha HxW) of the cloud seen from the frame's pose, over a black background, with a
    screen-space low-pass filter of `lowpass` pixels."""
    out = Rasterizer(device, frame.width, frame.height, lowpass=lowpass).forward(Surfels.from_cloud(cloud, device=device),
                                                               frame.K, frame.T_wc, with_counts=False)
    return out.color_image().copy(), out.alpha.numpy().reshape(frame.height, frame.width).copy()


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


@pytest.mark.parametrize("lowpass", [0.0, 0.7])
@pytest.mark.parametrize("surfels_as_points", [False, True], ids=["particle_field", "points"])
def test_written_map_renders_like_the_original(mapped, tmp_path, surfels_as_points, lowpass):
    device, cloud, frames = mapped
    # Split the map over two chunks, as a run does, so reading back has to gather prims.
    half = np.arange(len(cloud)) < len(cloud) // 2
    writer = StageWriter(tmp_path, surfels_as_points=surfels_as_points)
    writer.write_update(0, {}, surfels={0: cloud.subset(half), 7: cloud.subset(~half)})
    back = read_surfels(tmp_path / "scene.usda")
    assert len(back) == len(cloud)
    for frame in (frames[0], frames[-1]):
        original, alpha = render(cloud, frame, device, lowpass)
        assert alpha.mean() > 0.8  # the map covers the training view: the comparison is not of empty images
        again, _ = render(back, frame, device, lowpass)
        assert psnr(original, again) > MIN_PSNR_DB
