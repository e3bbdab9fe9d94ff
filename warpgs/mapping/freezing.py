"""Freezing (paper §3.4): what each surfel has seen, and the regions whose surfels were observed often enough
with a loss low enough to leave the optimisation."""

from __future__ import annotations

import warp as wp

from ..cells import unpack_cells
from ..kernels import freezing as freezing_kernels
from .surfels import FROZEN, TRANSPARENT

__all__ = ["Freezing"]


class Freezing:
    """The Mapper's freezing: the observation counts and per-surfel loss of its state, and its frozen and live
    regions (cells of region_size)."""

    def _observe(self, rendered, rgb, depth):
        """Count, per surfel, the frames that see it (see `count_observations`), and the loss it shows where it is
        the visible surface."""
        n = self.surfels.count
        if n == 0:
            return
        st = self.state
        st.loss_hits.zero_()
        st.loss_sum.zero_()
        wp.launch(freezing_kernels.observe_surfels, dim=self.width * self.height, device=self.device, inputs=[
            rendered.front_id, rendered.depth, rendered.color, depth, rgb, self.cfg.lambda_color,
            self.cfg.lambda_depth, st.loss_hits, st.loss_sum])
        wp.launch(freezing_kernels.count_observations, dim=n, device=self.device, inputs=[
            st.loss_hits, rendered.contrib_count, rendered.hidden_count, st.observations])

    def _freeze(self) -> int:
        """Freeze every region whose opaque surfels were observed n_obs times (median) and whose mean
        per-pixel loss is below eps_gs: its opaque surfels observed n_obs times themselves leave the
        optimisation. The others, and surfels added later, freeze once observed as often; transparent ones
        never do. Returns the number of regions frozen for the first time; `live_regions` becomes the regions
        still holding an opaque surfel that is optimised."""
        n = self.surfels.count
        if n == 0:
            self.live_regions = set()
            return 0
        s, st, dev, cfg, scratch = self.surfels, self.state, self.device, self.cfg, self._scratch
        # the surfels sorted by region (stable: by index within one), the regions numbered in key order
        keys = scratch.get("region_keys", 2 * n, wp.int64)  # (the sort's room)
        order = scratch.get("region_order", 2 * n, wp.int32)
        wp.launch(freezing_kernels.region_keys, n, device=dev, inputs=[s.means, float(self.region_size), keys, order])
        wp.utils.radix_sort_pairs(keys, order, n)
        starts, scan = (scratch.get(name, n, wp.int32) for name in ("region_starts", "region_scan"))
        wp.launch(freezing_kernels.region_starts, n, device=dev, inputs=[keys, starts])
        wp.utils.array_scan(starts, scan, inclusive=True)
        regions = int(scratch.read(scan[n - 1:])[0])
        first = scratch.get("region_first", regions, wp.int32)
        region_key = scratch.get("region_key", regions, wp.int64)
        wp.launch(freezing_kernels.region_first, n, device=dev, inputs=[keys, starts, scan, first, region_key])
        # the median, not the mean: surfels just added to fill a hole must not hold a well-seen region back
        # (counts clipped at twice n_obs decide it the same way: a middle pair (a, b) with a < n_obs reaches
        # it only if b >= 2 n_obs - a, which the clipping keeps)
        histogram = scratch.get("region_histogram", (regions, 2 * cfg.n_obs + 1), wp.int32)
        histogram.zero_()
        wp.launch(freezing_kernels.region_histogram, n, device=dev, inputs=[
            scan, order, s.flags, st.observations, TRANSPARENT, histogram])
        ready = scratch.get("region_ready", regions, wp.int32)
        wp.launch(freezing_kernels.region_ready, regions, device=dev, inputs=[
            first, n, order, st.loss_sum, st.loss_hits, histogram, cfg.n_obs, float(cfg.eps_gs), ready])
        # only the region's well-observed opaque surfels: one just added to fill a hole must stay prunable, and
        # transparent ones (view-dependent colour, never the front surface) stay prunable for good, or each
        # revisit's would freeze in turn and a long scan of the same place would grow without bound
        frozen_count = scratch.get("frozen_count", 1, wp.int32)
        frozen_count.zero_()
        live = scratch.get("region_live", regions, wp.int32)
        live.zero_()
        wp.launch(freezing_kernels.freeze_ready, n, device=dev, inputs=[
            scan, order, ready, st.observations, cfg.n_obs, FROZEN, TRANSPARENT, s.flags, frozen_count, live])
        keys = scratch.read(region_key)
        self.live_regions = {tuple(k) for k in unpack_cells(keys[scratch.read(live).astype(bool)]).tolist()}
        if int(scratch.read(frozen_count)[0]) == 0:
            return 0
        ready_keys = keys[scratch.read(ready).astype(bool)]
        newly = {tuple(k) for k in unpack_cells(ready_keys).tolist()} - self.frozen_regions
        self.frozen_regions |= newly
        return len(newly)
