"""Pruning (paper §3.3): the counts of what each surfel showed in a frame's views, and the surfels dropped for
them."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import pruning as pruning_kernels
from ..kernels import splat as splat_kernels
from .surfels import FROZEN, TRANSPARENT

__all__ = ["Pruning", "MIN_TRANSPARENT_OPACITY"]

MIN_TRANSPARENT_OPACITY = 0.005
"""Transparent surfels fainter than this are pruned, however often they contributed."""


class Pruning:
    """The Mapper's pruning: the per-surfel totals of its state (contributions, depth wins, hidden pixels) over
    the window iterations, and the ids of pruned surfels it releases."""

    def _count_window_views(self):
        """The pruning counts from a whole render of each window frame. Iterations over a sample of tiles cannot
        give them: a surfel whose footprint straddles the sample could show its faint edge there and win its
        depth outside, and would be pruned as a surfel that never gives depth."""
        st, window = self.state, self.keyframes.window
        for total in (st.total_contrib, st.total_depth_win, st.total_hidden):
            total.zero_()
        slots = window.filled()
        for slot in slots:
            K, T = window.cameras[slot]
            out = self.raster.forward(self.surfels, K, T, target_depth=window.depth[slot])
            self._accumulate_counts(out)
        self._window_iterations = len(slots)

    def _accumulate_counts(self, out):
        st, n = self.state, self.surfels.count
        wp.launch(pruning_kernels.accumulate_counts, dim=n, device=self.device, inputs=[
            n, out.contrib_count, out.depth_win_count, out.hidden_count, st.total_contrib, st.total_depth_win,
            st.total_hidden])

    def _prune(self) -> int:
        """Among the surfels being optimised (frozen ones stay), drop opaque surfels that were in view in this
        frame's iterations on window frames but never gave the depth, and transparent ones that barely
        contributed there.

        Except opaque surfels that showed through behind a correct depth (one that agrees with the sensor):
        they are a surface hidden by a nearer one in these views, the only record of what other views saw,
        and dropping them erodes the map as the camera moves on. One behind a wrong depth stays prunable, or
        a view that the map gets wrong would keep adding surfels behind the error. And except opaque surfels
        with no other opaque surfel that stays within half the surfel spacing: views that see a surface at a
        grazing angle, one pixel spanning several surfels, give its depth to one of them only, yet the mesh
        needs them all (surfel centres are its vertices), while a copy of a surfel beside it still goes."""
        n = self.surfels.count
        if n == 0 or self._window_iterations == 0:
            return 0
        s, st, dev, scratch = self.surfels, self.state, self.device, self._scratch
        mark, keep, drop = (scratch.get(name, n, wp.int32) for name in ("prune_mark", "prune_keep", "prune_drop"))
        wp.launch(pruning_kernels.prune_marks, n, device=dev, inputs=[
            st.total_contrib, st.total_depth_win, st.total_hidden, s.flags, s.opacity_logits,
            self._window_iterations, FROZEN, TRANSPARENT, MIN_TRANSPARENT_OPACITY, mark])
        radius = 0.5 * self.surfel_spacing  # one neighbour is enough: cells of the radius, searched at once
        self._prune_grid.build(s.means[:n], radius)
        wp.launch(pruning_kernels.prune_kept, n, device=dev, inputs=[
            self._prune_grid.grid.id, s.means, s.flags, mark, TRANSPARENT, radius, keep, drop])
        index, dropped = scratch.flagged([keep, drop], "prune")
        if dropped.shape[0] == 0:
            return 0
        dropped_uids = scratch.get("prune_uids", dropped.shape[0], wp.int32)
        wp.launch(splat_kernels.gather, dropped.shape[0], device=dev, inputs=[st.uid, dropped, dropped_uids])
        self._released_uids = np.concatenate([self._released_uids, scratch.read(dropped_uids)])
        kept = index.shape[0]
        s.keep(index, kept)
        self.optimizer.state.compact(index, kept)
        st.compact(index, kept)
        return n - kept
