"""The embeddable API: feed posed RGB-D frames, get a growing mesh and a renderable surfel map.

    rec = Reconstructor(config, device="cuda:0")
    for frame in frames:
        delta = rec.step(frame)          # MeshDelta: chunk ids added / changed / removed
    mesh = rec.mesh()                    # wp.Mesh for wp.mesh_query_point / wp.mesh_query_ray
    rgb, depth = rec.render(T_wc, K, width, height)
"""

from __future__ import annotations

import json
import math
import time
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import warp as wp

from .arrays import SurfelCloud
from .config import Config
from .device import resolve_device
from .eval.view_quality import TrainingViewQuality
from .mapping.mapper import FrameStats, Mapper
from .mapping.pose_alignment import PoseAlignment
from .mapping.splat import Rasterizer
from .meshing.mesh_delta import MeshDelta
from .meshing.mesh_store import MeshStore
from .meshing.store_feed import StoreChanges, StoreFeed
from .points.pointcloud import PointCloudBuilder
from .sources.frame import Frame

__all__ = ["Reconstructor", "MeshDelta"]


class Reconstructor:
    """Online reconstruction of one scene on one device (`device`: a Warp device, or its name as the command line
    takes it: 'auto', 'cpu', 'cuda', 'cuda:N'; default: Warp's).

    Frames must all have the same size. Lengths are metres, poses camera-to-world in OpenCV axes.
    """

    def __init__(self, config: Config, *, device=None):
        self.config = config
        # a name goes through the command line's rules: "auto", and a clear error for a CUDA device not there
        self.device = resolve_device(device, "Reconstructor")
        self._points: PointCloudBuilder | None = None
        self._mapper: Mapper | None = None
        self._alignment: PoseAlignment | None = None
        self.store = MeshStore(config.meshing, device=self.device)
        self.frames = 0
        self.last_stats: FrameStats | None = None
        self.last_pose: np.ndarray | None = None  # the pose the last frame was mapped at (see mapping.align_poses)
        self.last_ms: dict[str, float] = {}
        self._quality = TrainingViewQuality(self.device)
        self._feed = StoreFeed(self.device)
        self._frozen_regions: set = set()
        # meshing.overlap: the last frame's mesh update, waiting to run during the next step (or flush)
        self._pending: _PendingUpdate | None = None
        self._carried = MeshDelta()  # what an internal flush changed, reported with the next delta
        self._mesh_stream = wp.Stream(self.device) if config.meshing.overlap and self.device.is_cuda else None

    def _start_mapping(self, width: int, height: int):
        """The per-frame point-cloud builder and the mapper, for frames of this size."""
        src = self.config.source
        self._points = PointCloudBuilder(width, height, device=self.device, min_depth=src.min_depth,
                                         max_depth=src.max_depth)
        self._mapper = Mapper(self.config, width, height, device=self.device)
        if self.config.resolved_align_poses():
            self._alignment = PoseAlignment(self.device, width, height)

    def _ensure_size(self, frame: Frame):
        if self._mapper is None:
            self._start_mapping(frame.width, frame.height)
        elif (frame.width, frame.height) != (self._mapper.width, self._mapper.height):
            from .errors import FrameError

            raise FrameError(frame.index, frame.describe(), f"frame is {frame.width}x{frame.height} but the "
                             f"scan started at {self._mapper.width}x{self._mapper.height}")

    def aligned_pose(self, frame: Frame) -> np.ndarray:
        """The frame's camera-to-world pose aligned to the map as `step` aligns it (mapping.align_poses), without
        mapping the frame (e.g. to render a view that was not mapped where its camera was); with alignment off,
        or before the first frame, the given pose."""
        if self._alignment is None:
            return frame.T_wc
        return self._alignment.align(self._mapper.raster, self._mapper.surfels, frame.index, frame.depth, frame.K,
                                     frame.T_wc)

    def step(self, frame: Frame) -> MeshDelta:
        """Map one frame (warpgs.Frame: rgb, depth in metres, K in pixels, T_wc camera-to-world in OpenCV
        axes) and update the mesh where it changed. Returns the MeshDelta of chunk ids added, changed and
        removed by this frame (contents: `self.store.chunk(id)`). FrameError if the frame's size differs
        from the first frame's. `last_ms` then holds the step's host milliseconds by stage (see _StageClock).

        With meshing.overlap the mesh update of a frame runs during the next step, while the device optimises
        that frame's map: the delta returned is then the previous frame's, and `flush()` brings the mesh up to
        date (`mesh()`, `state_dict()` and `save()` do so themselves)."""
        self._ensure_size(frame)
        clock = _StageClock()
        if self._alignment is not None:
            aligned = self.aligned_pose(frame)
            self._alignment.keep(frame.index, frame.T_wc, aligned)
            frame = replace(frame, T_wc=aligned)
            clock.lap("align")
        self.last_pose = frame.T_wc
        # The update beside this step waits for what the device stream did before it (store arrays written
        # between steps, such as the frozen-chunk mask that chunk_ids_at may extend), not for this step's work.
        before = None if self._mesh_stream is None else wp.get_stream(self.device).record_event()
        points = self._points.build(frame)
        clock.lap("points")
        pending, self._pending = self._pending, None
        started, failed = [], []

        def update_beside():
            # What the update changed is carried at once, so that nothing failing later in this step loses it.
            # A failing update lets the map step finish (the map stays as it would without overlap) and is raised
            # once the frame is mapped; the feed did not commit it, so the next changes send it again.
            started.append(True)
            try:
                self._carried = self._carried.then(self._update_mesh(pending, after=before))
            except Exception as err:  # noqa: BLE001 - raised again below
                failed.append(err)

        try:
            self.last_stats = self._mapper.step(frame, points, None if pending is None else update_beside)
        except BaseException:
            if not started:  # the update never ran: it still waits
                self._pending = pending
            raise
        self.frames += 1
        clock.lap("map")
        self._quality.add(self._mapper, frame)
        clock.lap("quality")
        changes = self._mesh_changes()
        if not self.config.meshing.overlap:
            delta = self._update_mesh(changes)
        else:
            self._pending, delta = changes, MeshDelta()
        clock.lap("mesh")
        self.last_ms = clock.ms
        if failed:
            raise failed[0]
        return self._reported(delta)

    def flush(self) -> MeshDelta:
        """Run the mesh update still waiting with meshing.overlap (none without it): the mesh then matches
        the map. Returns what it changed, with anything an earlier internal flush changed."""
        pending, self._pending = self._pending, None
        return self._reported(MeshDelta() if pending is None else self._update_mesh(pending))

    def _reported(self, delta: MeshDelta) -> MeshDelta:
        carried, self._carried = self._carried, MeshDelta()
        return carried.then(delta)

    def _mesh_changes(self) -> _PendingUpdate:
        """What the store needs to bring the mesh up to date with the map as it is now: the geometric set (eq. 8)
        where it changed (warpgs.meshing.store_feed: surfels that joined it or moved by more than tau since the mesh
        last saw them, and the ids that left it, pruned or no longer accurate; frozen surfels keep their
        membership), and the regions the mapper froze. Host copies: the map may change before the update runs."""
        m = self._mapper
        held = None if m.offload is None else m.offload.uids()  # moved off the device, still part of the mesh
        sent = self._feed.changes(m.surfels, m.state.uid, m.state.geo_residual, m.next_uid, self.config.meshing,
                                  held)
        return _PendingUpdate(sent, frozenset(m.frozen_regions), frozenset(m.live_regions))

    def _update_mesh(self, changes: _PendingUpdate, after: wp.Event | None = None) -> MeshDelta:
        """Hand the store `changes`; the frozen regions become frozen chunks. With a mesh stream (overlap on
        CUDA) its kernels queue there, beside the optimisation's, and it is drained before this returns; it
        starts once the device stream has reached `after` (an event recorded there), or all its work without.
        What keeps the two apart: the store reads back through ScratchBuffers (pinned buffers, the current
        stream), while `array.numpy()` reads through the legacy stream and so waits for the optimisation too;
        and Warp frees device memory on the legacy stream, which joins the streams: the store keeps its context
        triangulations until `release()` here (Warp before 1.20 also freed every array_scan's scratch that way)."""
        if self._mesh_stream is None:
            scope = nullcontext()
        else:
            scope = wp.ScopedStream(self._mesh_stream, sync_enter=after is None)
            if after is not None:
                self._mesh_stream.wait_event(after)
        with scope:
            try:
                sent = changes.sent
                delta = self.store.update(sent.ids, sent.positions, sent.normals, sent.colors, removed=sent.removed)
                self._feed.commit()
                self._freeze_chunks(changes.frozen_regions, changes.live_regions)
            finally:  # nothing of it may still run when the store is read from the other stream
                if self._mesh_stream is not None:
                    wp.synchronize_stream(self._mesh_stream)
        self.store.release()  # its temporaries, freed once it is done
        return delta

    def _freeze_chunks(self, regions, live):
        """Freeze the chunks of frozen regions that no live region (one still holding an optimised opaque
        surfel) lies close enough to for its changes to edit their faces (MeshStore.freeze)."""
        pending = [r for r in regions if r not in self._frozen_regions]
        if not pending:
            return
        size = self.config.meshing.chunk_size
        cubes = math.ceil(self.store.edit_reach / size)
        span = range(-cubes, cubes + 1)
        near_live = {(x + i, y + j, z + k) for x, y, z in live for i in span for j in span for k in span}
        fresh = [r for r in pending if r not in near_live]
        if not fresh:
            return
        centres = (np.asarray(fresh, np.float64) + 0.5) * size
        ids = self.store.chunk_ids_at(centres)
        self.store.freeze(ids)
        self._frozen_regions.update(fresh)

    # ---- views ---------------------------------------------------------------------------------------------------

    def counts(self) -> dict[str, int]:
        """{"surfels": live surfels in the map, "triangles": faces of the whole mesh}."""
        m = self._mapper
        if m is None:
            return {"surfels": 0, "triangles": self.store.triangle_count()}
        counts = {"surfels": m.surfels.count, "triangles": self.store.triangle_count()}
        if m.offload is not None:
            off = m.offload.counts()
            counts.update(surfels=m.surfels.count + off["host"] + off["disk"], surfels_on_device=m.surfels.count,
                          surfels_on_host=off["host"], surfels_on_disk=off["disk"])
        return counts

    def surfels(self, *, on_device_only: bool = False) -> SurfelCloud:
        """Host copy (SurfelCloud of NumPy arrays, world frame, metres) of the whole surfel map; a snapshot,
        so later steps do not change it. Its length is counts()["surfels"]. on_device_only: only the surfels on
        the device (memory budgets move others off it), without reading any back from host memory or disk."""
        if self._mapper is None:
            return SurfelCloud(*(np.zeros((0, w), np.float32) for w in (3, 4, 3)), np.zeros(0, np.float32),
                               np.zeros((0, 3), np.float32))
        live = self._mapper.surfels.to_cloud()
        offload = self._mapper.offload
        return live if offload is None or on_device_only else SurfelCloud.concatenate([live, offload.cloud()])

    def mesh(self, finished: bool = True) -> wp.Mesh:
        """The whole mesh as a wp.Mesh on the reconstructor's device (world frame, metres), for
        wp.mesh_query_point / wp.mesh_query_ray in user kernels (pass `mesh.id`). Built once per mesh
        change and cached: call again after `step` for the current mesh; keep a reference while a kernel
        uses it. It includes the boundary margin (warpgs.meshing.margin): `mesh.indices` holds the vertex indices of
        the counts()["triangles"] triangles of the chunks, then those closing small holes, then the margin's.
        finished=False: the chunks' triangles alone, without the host work of finishing (which grows with
        the mesh's open boundary), for queries made while the scan goes on."""
        self._flush_internally()
        return self.store.wp_mesh(self.device, finished)

    def render(self, T_wc, K, width: int, height: int, background=(0.0, 0.0, 0.0)):
        """Render the surfel map from camera-to-world pose T_wc (4x4, OpenCV axes) with pinhole K (3x3,
        pixels) at width x height pixels over `background` (RGB in [0, 1]): returns (rgb HxWx3 float32 in
        [0, 1], depth HxW float32 metres along the optical axis, 0 where no opaque surfel)."""
        if self._mapper is None:
            return np.zeros((height, width, 3), np.float32), np.zeros((height, width), np.float32)
        raster = self._mapper.raster
        if (raster.width, raster.height) != (width, height):
            raster = Rasterizer(self.device, width, height, lowpass=raster.lowpass)
        out = raster.forward(self._mapper.surfels, np.asarray(K), np.asarray(T_wc), background, with_counts=False)
        return np.clip(out.color_image(), 0.0, 1.0), out.depth_image()

    def quality(self) -> dict[str, float]:
        """Rendering quality on the training views seen so far (PSNR, depth error), see TrainingViewQuality."""
        return self._quality.summary()

    # ---- checkpoints ---------------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole reconstruction (map, optimiser, mesh store, bookkeeping) as a flat dict of NumPy arrays,
        with the settings it depends on, so `load_state_dict` can refuse a config that would not continue it."""
        from .io.checkpoint import nest

        self._flush_internally()
        out = {"frames": np.array(self.frames), "settings": np.array(_settings_json(self.config)),
               **self._feed.state_dict(),
               "frozen_regions": np.array(sorted(self._frozen_regions), np.int64).reshape(-1, 3),
               **nest("quality", self._quality.state_dict()), **nest("store", self.store.state_dict())}
        if self._mapper is not None:
            out.update(nest("mapper", self._mapper.state_dict()))
        if self._alignment is not None:
            out.update(nest("alignment", self._alignment.state_dict()))
        return out

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Continue from `state_dict()` output. ConfigError if this reconstructor's mapping, meshing or source
        settings differ from the ones the state was made with (source.max_frames may differ)."""
        from .errors import ConfigError
        from .io.checkpoint import section

        saved, mine = json.loads(str(d["settings"])), json.loads(_settings_json(self.config))
        differ = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
        if differ:
            raise ConfigError(self.config.file, differ[0], "differs from the checkpoint (" + "; ".join(
                f"{k}: checkpoint {saved.get(k)!r}, now {mine.get(k)!r}" for k in differ[:3]) + ")")
        mapper = section(d, "mapper")
        if mapper:
            self._start_mapping(*(int(v) for v in mapper["size"]))
            self._mapper.load_state_dict(mapper)
            if self._alignment is not None:
                self._alignment.load_state_dict(section(d, "alignment"))
        self.store.load_state_dict(section(d, "store"))
        self.frames = int(d["frames"])
        self._feed.load_state_dict(d)
        self._frozen_regions = {tuple(int(v) for v in r) for r in d["frozen_regions"]}
        self._quality.load_state_dict(section(d, "quality"))
        self._pending, self._carried = None, MeshDelta()  # the state holds the mesh of all its frames

    def save(self, path) -> Path:
        """Write the reconstruction to `path` (a .npz checkpoint, written atomically); returns the path."""
        from .io.checkpoint import write_checkpoint

        path = write_checkpoint(path, self.state_dict())
        self.checkpoint_written()
        return path

    def _flush_internally(self) -> None:
        """flush() for views and checkpoints; its delta comes with the next step's or flush's."""
        if self._pending is not None:
            self._carried = self.flush()  # which includes what was carried so far

    def checkpoint_written(self) -> None:
        """Tell the reconstructor that its `state_dict()` is safely on disk: surfels spilled to disk and read
        back since the last checkpoint no longer need their files (see warpgs.mapping.offload)."""
        if self._mapper is not None and self._mapper.offload is not None:
            self._mapper.offload.drop_stale()

    def spilled_files(self) -> list[Path]:
        """The files of surfels spilled to disk under memory.host_budget_mb (warpgs.mapping.offload), [] without."""
        offload = None if self._mapper is None else self._mapper.offload
        return [] if offload is None else offload.spilled_files()

    def remove_spilled(self) -> None:
        """Delete the spilled files once nothing needs them (the end of a run that keeps no checkpoint): the
        surfels in them leave the map."""
        if self._mapper is not None and self._mapper.offload is not None:
            self._mapper.offload.remove_spilled()

    @classmethod
    def load(cls, path, config: Config, *, device=None) -> Reconstructor:
        """A reconstructor that continues from a checkpoint written by `save` (DataError if unreadable,
        ConfigError if `config` maps or meshes differently)."""
        from .io.checkpoint import read_checkpoint

        rec = cls(config, device=device)
        rec.load_state_dict(read_checkpoint(path))
        return rec


class _StageClock:
    """Host milliseconds between successive laps, by stage name (Reconstructor.last_ms).

    The stages of a step: "align" (with mapping.align_poses, the frame's pose against the map), "points" (the
    frame's oriented points), "map" (adding, optimising, pruning and freezing
    surfels; with meshing.overlap it includes the previous frame's mesh update, which runs beside the
    optimisation), "quality" (the training-view figures), "mesh" (the mesh update; with overlap only taking the
    changes from the map). Launches are asynchronous on CUDA: a stage's time there includes the device work of
    earlier stages that its first read-back waits for."""

    def __init__(self):
        self.ms: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, name: str):
        now = time.perf_counter()
        self.ms[name] = 1e3 * (now - self._last)
        self._last = now


@dataclass
class _PendingUpdate:
    """A mesh update taken from the map (StoreFeed.changes), the regions frozen by then and those still holding
    optimised opaque surfels."""

    sent: StoreChanges
    frozen_regions: frozenset
    live_regions: frozenset


UNCHECKED_SETTINGS = (("source", "max_frames"), ("source", "on_bad_frame"), ("meshing", "overlap"))


def _settings_json(config: Config) -> str:
    """The settings a saved reconstruction depends on, as JSON of dotted keys: mapping, meshing and the source
    (except max_frames, so a scan can be continued for longer, on_bad_frame, and meshing.overlap, which changes
    when the mesh is updated, not how)."""
    import dataclasses

    flat = {}
    for name in ("mapping", "meshing", "source"):
        for key, value in dataclasses.asdict(getattr(config, name)).items():
            if (name, key) not in UNCHECKED_SETTINGS:
                flat[f"{name}.{key}"] = value
    flat["mapping.window"], flat["mapping.iterations"] = config.resolved_window(), config.resolved_iterations()
    return json.dumps(flat, sort_keys=True)
