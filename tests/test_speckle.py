"""No colour speckle between the training views: a held-out view of a built-in scene, rendered from the map, holds
few pixels whose colour stands out from their 3x3 neighbourhood (warpgs.eval.image_metrics.speckle_share)."""

import itertools

import pytest
from conftest import DEVICES
from test_api import tiny_config

import warpgs
from warpgs.eval.image_metrics import speckle_share

MAPPED = range(8, 20)  # frames of the room's trajectory: the floor, the sofa and a wall
HELD_OUT = (11, 15)  # not mapped
# share of the pixels with sensor depth beyond what the captured image holds itself (about 10 pixels here): a
# colour learning rate 20 times the default (1e-1) exceeds it on both views (+0.3 and +0.2 %)
MAX_EXTRA_SPECKLE = 0.002


@pytest.mark.parametrize("device", DEVICES)
def test_held_out_views_hold_no_speckle(device):
    cfg = tiny_config(device, width=80, iterations=50, frames=MAPPED.stop)
    rec = warpgs.Reconstructor(cfg, device=device)
    held = []
    for frame in itertools.islice(warpgs.open_source(cfg.source, device=device), MAPPED.start, None):
        if frame.index in HELD_OUT:
            held.append(frame)
        else:
            rec.step(frame)
    assert len(held) == len(HELD_OUT)
    for frame in held:
        rgb, depth = rec.render(frame.T_wc, frame.K, frame.width, frame.height)
        valid = frame.depth > 0
        assert (depth[valid] > 0).mean() > 0.95, "the map should cover the held-out view"
        # sharp texture edges at this size make some pixels of the captured image speckle too
        share, captured = speckle_share(rgb, valid), speckle_share(frame.rgb, valid)
        assert share <= captured + MAX_EXTRA_SPECKLE, f"frame {frame.index}: {share:.4f} of the pixels are " \
                                                      f"speckle, of the captured image {captured:.4f}"
