"""What the mesh store gets from the map at each frame: the geometric set (eq. 8) where it changed.

The tables behind it (per surfel id: held by the store, and the position the store last got) live on the map's
device, so a frame costs a few kernels over the live surfels and a read-back of what changed, not a host copy
of the whole map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..config import MeshingConfig
from ..kernels import store_feed as store_feed_kernels
from ..mapping.surfels import FROZEN, TRANSPARENT, Surfels
from ..scratch import ScratchBuffers

__all__ = ["StoreFeed", "StoreChanges"]


@dataclass
class StoreChanges:
    """Surfels for the store (ids, and Nx3 positions, unit normals, colours) and the ids that left its set."""

    ids: np.ndarray
    positions: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    removed: np.ndarray


class StoreFeed:
    """Per surfel id, whether the mesh store holds it and where it last got it; `changes` tells what to send,
    `commit` records that the store took it (call it once the store's update succeeded)."""

    def __init__(self, device=None):
        self.device = wp.get_device(device)
        self._buf = ScratchBuffers(self.device)
        self._in_store = wp.zeros(0, dtype=wp.int32, device=self.device)
        self._store_pos = wp.zeros(0, dtype=wp.vec3, device=self.device)
        self._pending: tuple[wp.array, wp.array, wp.array] | None = None

    def _reserve(self, size: int):
        """Tables for ids below `size` (grown by doubling; new ids are not held)."""
        if size <= self._in_store.shape[0]:
            return
        size = max(size, 2 * self._in_store.shape[0])
        for name, dtype in (("_in_store", wp.int32), ("_store_pos", wp.vec3)):
            old, new = getattr(self, name), wp.zeros(size, dtype=dtype, device=self.device)
            if old.shape[0]:
                wp.copy(new, old, count=old.shape[0])
            setattr(self, name, new)

    def changes(self, surfels: Surfels, uid: wp.array, geo_residual: wp.array, id_count: int,
                meshing: MeshingConfig, held_elsewhere: np.ndarray | None = None) -> StoreChanges:
        """The store's changes at this frame. surfels, uid (stable ids below id_count) and geo_residual (the
        depth residual of eq. 8, metres): the live map on the device; held_elsewhere: ids of surfels off the
        device, which stay members. A surfel is sent when it is a member the store does not hold or one that
        moved more than meshing.tau since the store got it."""
        self._reserve(id_count)
        n, size, dev = surfels.count, self._in_store.shape[0], self.device
        alive = self._buf.get("alive", size, wp.int32)
        alive.zero_()
        send = self._buf.get("send", n, wp.int32)
        wp.launch(store_feed_kernels.mark_members, n, device=dev, inputs=[
            surfels.means, surfels.opacity_logits, geo_residual, surfels.flags, uid, float(meshing.opacity_min),
            float(meshing.tau), FROZEN, TRANSPARENT, self._in_store, self._store_pos, alive, send])
        if held_elsewhere is not None and len(held_elsewhere):
            ids = self._buf.write("held", np.asarray(held_elsewhere, np.int32), wp.int32)
            wp.launch(store_feed_kernels.mark_alive, len(held_elsewhere), device=dev, inputs=[ids, alive])
        left = self._buf.get("left", size, wp.int32)
        wp.launch(store_feed_kernels.mark_left, size, device=dev, inputs=[self._in_store, alive, left])
        sent, removed = self._buf.flagged([send, left], "feed")  # surfel slots; ids (the tables' index)
        ids = self._buf.get("sent_ids", sent.shape[0], wp.int32)
        vectors = self._buf.get("sent_vectors", (sent.shape[0], 3), wp.vec3)
        wp.launch(store_feed_kernels.gather_sent, sent.shape[0], device=dev, inputs=[
            sent, uid, surfels.means, surfels.rotations, surfels.colors, ids, vectors])
        self._pending = (ids, vectors, removed)
        columns = self._buf.read(vectors)
        return StoreChanges(self._buf.read(ids).astype(np.int64), *(columns[:, c] for c in range(3)),
                            self._buf.read(removed).astype(np.int64))

    def commit(self):
        """The store took the last `changes`: it holds the sent ids at their positions, and not the removed."""
        ids, vectors, removed = self._pending
        self._pending = None
        wp.launch(store_feed_kernels.forget_left, removed.shape[0], device=self.device,
                  inputs=[removed, self._in_store])
        wp.launch(store_feed_kernels.record_sent, ids.shape[0], device=self.device,
                                                                                 inputs=[ids, vectors, self._in_store,
                                                                                 self._store_pos])

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"in_store": self._in_store.numpy().astype(bool), "store_pos": self._store_pos.numpy().copy()}

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        held = np.asarray(d["in_store"], bool)
        self._in_store = wp.array(held.astype(np.int32), dtype=wp.int32, device=self.device)
        self._store_pos = wp.array(np.asarray(d["store_pos"], np.float32).reshape(len(held), 3), dtype=wp.vec3,
                                   device=self.device)
        self._pending = None
