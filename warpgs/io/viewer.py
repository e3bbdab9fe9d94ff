"""Watch a reconstruction in Rerun (rerun-sdk, `pip install 'warpgs[viewer]'`): the camera, its frames, the map's
render of them, the mesh growing chunk by chunk, the surfels and the figures of every frame.

    import rerun as rr
    rr.init("my_app", spawn=True)              # or any RecordingStream, passed as recording=
    logger = RerunLogger(rec)
    for frame in frames:
        logger.log_frame(frame, rec.step(frame))
    logger.finish()

Everything is logged on the `frame` timeline (the frames' source indices), in metres, world axes as the scene
has them (ViewCoordinates on `world`, Z up unless said otherwise). Entities:
  world/camera               Transform3D: the camera-to-world pose T_wc
  world/camera/image         Pinhole: K and the image size, camera axes as OpenCV's (x right, y down, z forward)
  world/camera/image/rgb     Image: the input colour;  .../depth  DepthImage: the input depth (metres)
  world/mesh/chunk_<id>      Mesh3D of one mesh chunk, logged again only when a MeshDelta changes it, cleared when
                             it is removed
  world/mesh/finish          Mesh3D at the end (finish): the faces closing small holes and the boundary margin, so
                             that the chunks and it together are mesh.ply
  world/surfels              Points3D: surfel centres, colours, and radii of the larger of each surfel's two
                             standard deviations; at most max_surfels, an even sample of the map beyond that
  map/rgb, map/depth         Image and DepthImage: the map rendered from the frame's pose after mapping it
  stats/ms/<stage>           Scalars: host milliseconds of each stage of the step (Reconstructor.last_ms)
  stats/surfels, stats/triangles, stats/psnr   Scalars: the map's surfels, the mesh's triangles, the PSNR (dB)
                             of map/rgb against the input colour
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..arrays import SurfelCloud
from ..config import VIEWER_MAX_SURFELS
from ..meshing.mesh_delta import FinishedMesh, MeshDelta
from ..sources.frame import Frame

__all__ = ["RerunLogger", "RECORDING_NAME", "blueprint", "open_run_logger"]

RECORDING_NAME = "run.rrd"  # in the output folder


def psnr(rendered: np.ndarray, target: np.ndarray) -> float:
    """PSNR (dB) of a render against its input, colours in [0, 1]: the training-view figure of one frame."""
    return 10 * float(np.log10(1.0 / max(float(np.mean((rendered - target) ** 2)), 1e-12)))


def _rgb8(colors: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] as uint8, the compact form Rerun stores."""
    return (np.clip(colors, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


class RerunLogger:
    """Logs a Reconstructor's frames, mesh deltas and figures into a Rerun recording (module docstring: entities).

    reconstructor: the warpgs.Reconstructor whose steps are logged. recording: the rerun.RecordingStream to log
    into (default: Rerun's current one, as `rr.init` sets it). every: log every this many frames; the mesh
    changes of the frames in between come with the next logged one, so the mesh is always complete. max_surfels:
    cap on the surfels logged per frame. up_axis: "Z" or "Y", the world's up axis. Chunks the store already
    holds (a reconstructor that was loaded or has run before) are logged with the first logged frame.
    """

    def __init__(self, reconstructor, *, recording=None, every: int = 1, max_surfels: int = VIEWER_MAX_SURFELS,
                 up_axis: str = "Z"):
        import rerun as rr

        self._rr = rr
        self.rec = reconstructor
        self.recording = recording if recording is not None else rr.get_data_recording()
        if self.recording is None:
            raise ValueError("RerunLogger: no Rerun recording: call rerun.init(...) first or pass recording=")
        if every < 1 or max_surfels < 0:
            raise ValueError(f"RerunLogger: every must be >= 1 and max_surfels >= 0, got {every} and {max_surfels}")
        self.every, self.max_surfels = every, max_surfels
        self._pending = MeshDelta(changed=reconstructor.store.chunk_ids())
        self._frames = 0  # frames handed to log_frame
        self._unlogged: Frame | None = None  # the last frame, where it was not logged
        axes = {"Z": rr.ViewCoordinates.RIGHT_HAND_Z_UP, "Y": rr.ViewCoordinates.RIGHT_HAND_Y_UP}[up_axis]
        self._log("world", axes, static=True)

    def _log(self, path: str, *archetypes, static: bool = False):
        self.recording.log(path, *archetypes, static=static)

    def mesh_changed(self, delta: MeshDelta) -> None:
        """Note a MeshDelta of the reconstructor's (from step or flush); it is logged with the next logged frame,
        or by finish."""
        self._pending = self._pending.then(delta)

    def log_frame(self, frame: Frame, delta: MeshDelta | None = None) -> None:
        """Log `frame` right after `Reconstructor.step(frame)` returned `delta` (every `every`-th frame; the first
        is always logged)."""
        if delta is not None:
            self.mesh_changed(delta)
        logged = self._frames % self.every == 0
        self._frames += 1
        self._unlogged = None if logged else frame
        if logged:
            self._log_all(frame)

    def finish(self, finished: FinishedMesh | None = None) -> None:
        """Log what is still pending at the last frame (the whole last frame where it was skipped) and, given the
        finished mesh (MeshStore.finished_mesh), its faces beyond the chunks' as world/mesh/finish."""
        if self._unlogged is not None:
            self._log_all(self._unlogged)
            self._unlogged = None
        else:
            self._log_mesh()
        if finished is not None:
            vertices, faces, normals, colors = finished.arrays()
            used, local = np.unique(faces[finished.stored_faces:], return_inverse=True)
            self._log_triangles("world/mesh/finish", vertices[used], local.reshape(-1, 3), normals[used],
                                colors[used])

    def _log_all(self, frame: Frame):
        rr = self._rr
        self.recording.set_time("frame", sequence=int(frame.index))
        self._log("world/camera", rr.Transform3D(translation=frame.T_wc[:3, 3], mat3x3=frame.T_wc[:3, :3]))
        self._log("world/camera/image", rr.Pinhole(image_from_camera=frame.K, resolution=[frame.width, frame.height],
                                                   camera_xyz=rr.ViewCoordinates.RDF))
        self._log("world/camera/image/rgb", rr.Image(_rgb8(frame.rgb)))
        self._log("world/camera/image/depth", rr.DepthImage(frame.depth.astype(np.float32), meter=1.0))
        self._log_mesh()
        self._log_surfels(self.rec.surfels(on_device_only=True))
        # rendered again rather than kept from the training-view figures, which stay on the device
        rgb, depth = self.rec.render(frame.T_wc, frame.K, frame.width, frame.height)
        self._log("map/rgb", rr.Image(_rgb8(rgb)))
        self._log("map/depth", rr.DepthImage(depth, meter=1.0))
        self._log("stats/psnr", rr.Scalars(psnr(rgb, frame.rgb)))
        for stage, ms in self.rec.last_ms.items():
            self._log(f"stats/ms/{stage}", rr.Scalars(ms))
        counts = self.rec.counts()
        self._log("stats/surfels", rr.Scalars(counts["surfels"]))
        self._log("stats/triangles", rr.Scalars(counts["triangles"]))

    def _log_mesh(self):
        delta, self._pending = self._pending, MeshDelta()
        for cid, chunk in self.rec.store.chunks([*delta.added, *delta.changed]).items():
            self._log_triangles(f"world/mesh/chunk_{cid}", chunk.vertices, chunk.faces, chunk.normals, chunk.colors)
        for cid in delta.removed:
            self._log(f"world/mesh/chunk_{cid}", self._rr.Clear(recursive=False))

    def _log_triangles(self, path: str, vertices, faces, normals, colors):
        self._log(path, self._rr.Mesh3D(vertex_positions=vertices, triangle_indices=faces, vertex_normals=normals,
                                        vertex_colors=_rgb8(colors)))

    def _log_surfels(self, cloud: SurfelCloud):
        if len(cloud) > self.max_surfels:  # an even sample: the same surfels from frame to frame while none is added
            cloud = cloud.subset(np.linspace(0, len(cloud) - 1, self.max_surfels).astype(np.int64))
        self._log("world/surfels", self._rr.Points3D(cloud.positions, colors=_rgb8(cloud.colors),
                                                     radii=cloud.scales[:, :2].max(axis=1)))

    def close(self) -> None:
        """Send everything logged so far and detach the recording's sinks (closing a file sink's file); a viewer
        that cannot be reached costs a warning on stderr, not the recording."""
        try:
            self.recording.flush(timeout_sec=5.0)
        except RuntimeError as err:  # rerun raises this where a viewer never connected
            print(f"warpgs: warning: Rerun viewer: {err}", file=sys.stderr)
        self.recording.disconnect()


def blueprint():
    """The viewer layout of a run (a rerun.blueprint.Blueprint): the 3D world large, showing the mesh and the
    camera (the surfels start hidden and the input depth's point cloud is left out: both would hide the mesh),
    beside the input and the map's render, colour over depth, and the figures over the frames. Send it with `rr.send_blueprint(blueprint())` to a recording a RerunLogger logs into."""
    import rerun.blueprint as rrb

    def images(name, origin):
        return rrb.Vertical(rrb.Spatial2DView(name=f"{name} colour", origin=origin, contents="$origin/rgb"),
                            rrb.Spatial2DView(name=f"{name} depth", origin=origin, contents="$origin/depth"))

    figures = rrb.Vertical(rrb.TimeSeriesView(name="milliseconds per stage", origin="/stats/ms"),
                           rrb.TimeSeriesView(name="PSNR (dB)", origin="/stats/psnr"),
                           rrb.TimeSeriesView(name="surfels", origin="/stats/surfels"),
                           rrb.TimeSeriesView(name="triangles", origin="/stats/triangles"))
    world = rrb.Spatial3DView(name="world", origin="/world", contents=["+ $origin/**", "- /world/camera/image/depth"],
                              overrides={"/world/surfels": rrb.EntityBehavior(visible=False)})
    return rrb.Blueprint(rrb.Horizontal(world, images("input", "/world/camera/image"), images("map", "/map"), figures,
                                        column_shares=[4, 1.5, 1.5, 2]), collapse_panels=True)


def open_run_logger(cfg, folder: Path, reconstructor, up_axis: str = "Z") -> RerunLogger | None:
    """The logger of a command-line run (output.viewer / output.record), recording to <folder>/run.rrd and, with a
    viewer, streaming to the one at output.connect or to one it starts; None when both are off."""
    out = cfg.output
    if not out.uses_rerun():
        return None
    import rerun as rr

    recording = rr.RecordingStream("warpgs")
    sinks = [rr.FileSink(Path(folder) / RECORDING_NAME)]
    if out.viewer == "rerun":
        if out.connect is None:
            rr.spawn(connect=False, recording=recording)
        sinks.append(rr.GrpcSink(out.connect))  # the default address is the one spawn starts the viewer at
    recording.set_sinks(*sinks, default_blueprint=blueprint())
    recording.send_recording_name(cfg.name)
    return RerunLogger(reconstructor, recording=recording, every=out.viewer_every, max_surfels=out.viewer_max_surfels,
                       up_axis=up_axis)
