"""Scratch device arrays reused between calls, read-backs through a reused pinned host buffer, and stream
compaction into them."""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import scratch as scratch_kernels

__all__ = ["ScratchBuffers"]


class ScratchBuffers:
    """Arrays that grow by doubling and are otherwise reused between calls."""

    def __init__(self, device):
        self.device = wp.get_device(device)
        self._arrays: dict[str, wp.array] = {}
        self._views: dict[str, wp.array] = {}  # name -> the last view handed out
        self._staging: dict = {}  # dtype -> pinned host array for read-backs
        self._outbound: dict[str, wp.array] = {}  # name -> pinned host array for uploads
        self._in_flight = False  # an upload from a pinned buffer may still be running

    def get(self, name: str, shape, dtype) -> wp.array:
        """A `shape` view of the flat array kept for `name`, which grows by doubling (another dtype replaces
        it: keep one dtype per name). Sized by element count, so a (k, n) array whose n changes from call to
        call reuses its memory too: reallocating it would free the old one, which on a GPU waits for every
        stream's work (see warpgs.api's overlapped updates)."""
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        view = self._views.get(name)
        # making a view costs more than most kernels it feeds
        if view is not None and view.shape == shape and view.dtype == dtype:
            return view
        size = int(np.prod(shape))
        a = self._arrays.get(name)
        if a is None or a.shape[0] < size or a.dtype != dtype:
            cap = max(size, 2 * a.shape[0] if a is not None and a.dtype == dtype else 0, 1)
            a = wp.empty(cap, dtype=dtype, device=self.device)
            self._arrays[name] = a
        view = a[:size]
        if len(shape) > 1:
            view = view.reshape(shape)
        self._views[name] = view
        return view

    def write(self, name: str, a: np.ndarray, dtype) -> wp.array:
        """The host array `a` copied into the scratch array `name` (valid until that name is used again).
        To a GPU it goes through a pinned buffer kept for the name: the copy runs asynchronously and saves
        allocating a device array per upload."""
        inner = getattr(dtype, "_shape_", ())
        shape = a.shape[: a.ndim - len(inner)]
        if self.device.is_cpu:
            out = self.get(name, shape, dtype)
            out.assign(a)
            return out
        size = int(np.prod(shape))
        stage = self._outbound.get(name)
        if stage is None or stage.shape[0] < size or stage.dtype != dtype:
            stage = self._outbound[name] = wp.empty(max(size, 64), dtype=dtype, device="cpu", pinned=True)
        elif self._in_flight:
            wp.synchronize_stream(wp.get_stream(self.device))  # the last copy from it may still be running
        self._in_flight = True
        stage.numpy()[:size] = a.reshape(size, *inner)
        out = self.get(name, shape, dtype)
        if size:
            wp.copy(out.flatten(), stage, count=size)
        return out

    def read(self, a: wp.array) -> np.ndarray:
        """A host copy of a contiguous array. From a GPU it goes through a pinned buffer kept for the dtype,
        which saves allocating a host array per read-back (most read-backs are a few counts)."""
        if self.device.is_cpu:
            return a.numpy().copy()
        stage = self._staging.get(a.dtype)
        if stage is None or stage.shape[0] < a.size:
            size = max(a.size, 2 * stage.shape[0] if stage is not None else 0, 64)
            stage = self._staging[a.dtype] = wp.empty(size, dtype=a.dtype, device="cpu", pinned=True)
        if a.size:
            wp.copy(stage, a.flatten(), count=a.size)
            wp.synchronize_stream(wp.get_stream(self.device))
            self._in_flight = False
        host = stage.numpy()[: a.size]
        return host.reshape(a.shape + host.shape[1:]).copy()

    def flagged(self, flag_arrays: list[wp.array], name: str) -> list[wp.array]:
        """For each int32 flag array, the indices (int32, ascending) of its nonzero entries, in scratch arrays
        named after `name`; one read-back for all of them."""
        totals = self.get(name + "_totals", len(flag_arrays), wp.int32)
        scans = []
        for i, flags in enumerate(flag_arrays):
            scan = self.get(f"{name}{i}_scan", flags.shape[0], wp.int32)
            if flags.shape[0]:
                wp.utils.array_scan(flags, scan, inclusive=True)
            wp.launch(scratch_kernels.scan_total, dim=1, device=self.device, inputs=[scan, flags.shape[0], totals, i])
            scans.append(scan)
        out = []
        for i, (flags, scan, count) in enumerate(zip(flag_arrays, scans, self.read(totals).tolist())):
            index = self.get(f"{name}{i}", count, wp.int32)
            wp.launch(scratch_kernels.flagged_indices, flags.shape[0], device=self.device, inputs=[flags, scan, index])
            out.append(index)
        return out
