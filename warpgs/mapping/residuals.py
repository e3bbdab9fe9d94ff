"""The depth residual of eq. 8, from each frame: which surfels lie on the surface the frames measured, the
geometric set the mesh is built from."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import residuals as residuals_kernels
from ..points.pointcloud import OrientedPoints
from ..sources.frame import Frame

__all__ = ["GeometricResiduals", "RESIDUAL_WINDOW", "RESIDUAL_MIN_FACING", "RESIDUAL_CLAMP"]

RESIDUAL_WINDOW = 10
"""Views over which the depth residual of eq. 8 is averaged (running mean, then exponential)."""

RESIDUAL_MIN_FACING = 0.35
"""Views that see a surfel's front at a cosine below this (about 70 deg from its normal), or its back, say
nothing about its depth: at a silhouette its projection lands on pixels of the background, behind a thin
object's near side a pixel shows that near side, a few centimetres in front (within the occlusion test), and
on a surface seen that obliquely a pixel spans three times its frontal footprint, so the plane or depth it
gives is another surface's beyond a crease (the studio's shelf top, seen from across the room: surfels on it
to 0.1 mm failed eq. 8 from one such view; 0.2, 78 deg, gave 30-frame studio 99.40 % within 5 cm, this 99.45 %,
room and studio_kinect unchanged)."""

RESIDUAL_CLAMP = 1.5
"""One view's contribution to the residual's mean is clamped to this many meshing.tau: a view that measures
another surface (a near-parallel one within the occlusion test, a pixel plane beside a curved silhouette) cannot
outvote the views that measured the surfel, while a surfel consistently more than tau off still fails."""


class GeometricResiduals:
    """The Mapper's residuals: geo_residual and geo_residual_count of its state, from the frame's oriented points."""

    def _update_residuals(self, frame: Frame, points: OrientedPoints, slot: int):
        """Eq. 8's depth residual from this frame; a pixel's plane counts for surfels whose normal agrees with
        its own as the triangulation's neighbours must (meshing.normal_consistency)."""
        n = self.surfels.count
        if n == 0:
            return
        K, T = frame.K, frame.T_wc
        R_cw = T[:3, :3].T
        t_cw = -R_cw @ T[:3, 3]
        wp.launch(residuals_kernels.geometric_residual, dim=self.surfels.capacity, device=self.device, inputs=[
            n, self.surfels.means, self.surfels.rotations, self.keyframes.window.depth2d[slot], points.pixel_points,
            points.pixel_normals, points.pixel_valid, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
            float(K[1, 2]), wp.mat33(R_cw.astype(np.float32)), wp.vec3(t_cw.astype(np.float32)),
            RESIDUAL_WINDOW, self.cfg.add_depth_threshold, float(self.normal_consistency), RESIDUAL_MIN_FACING,
            float(self.residual_clamp), float(self.tau_depth_exponent),
            self.state.geo_residual, self.state.geo_residual_count])
