"""What a run writes while it goes and at the end: USD layers, the final mesh and surfels, accuracy figures."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..arrays import MeshChunk, SurfelCloud
from ..config import Config
from ..eval.evaluate import GT_SAMPLES, VisibilityTracker, mesh_metrics, sample_surface
from ..eval.image_metrics import psnr
from ..meshing.mesh_delta import MeshDelta
from ..sources.frame import Frame
from .viewer import RECORDING_NAME, open_run_logger

__all__ = ["RunOutputs"]

SUMMARY_PNG = "summary.png"
SUMMARY_PANEL_SIZE = (480, 360)  # pixels (width, height) of each mesh picture in summary.png


class RunOutputs:
    """Owns the output folder of one run.

    Every `layer_every` frames the mesh chunks that changed since the last layer and the surfels of the
    regions still being optimised (plus those that froze since) go into a new USD sublayer; frozen regions
    are never written again. `finish` writes the last layer (with the mesh's boundary margin), mesh.ply (the
    mesh and its margin) and surfels.ply, scores the mesh
    against the ground truth when the source has one (ground truth no frame saw is culled) and draws
    summary.png (the mesh, its error, the last input frame beside the surfel render of its pose and, where
    `held_out_view` (the source's) gives one, a view no frame mapped beside the render of that pose). With
    output.viewer or output.record every frame also goes to Rerun and run.rrd (warpgs.io.viewer).

    state: what `state_dict()` of the outputs of an earlier run into `folder` returned (a resumed run): the
    stage on disk is continued, layers and cameras included, instead of started afresh.
    """

    def __init__(self, cfg: Config, folder: Path, reconstructor, ground_truth=None,
                 state: dict[str, np.ndarray] | None = None,
                 held_out_view: Callable[[int], tuple[str, Frame] | None] | None = None):
        self.cfg, self.folder, self.rec = cfg, Path(folder), reconstructor
        self.writer = None
        if cfg.output.usd:
            from .usd import StageWriter

            options = {"surfels_as_points": cfg.output.surfels_as_points}
            self.writer = (StageWriter(self.folder, **options) if state is None else StageWriter.reopen(
                self.folder, json.loads(str(state["layers"])), _cameras_from_arrays(state, "stage_cameras"),
                **options))
        self.changed: set[int] = set()  # chunks to write in the next layer
        self.removed: set[int] = set()  # chunks to hide in the next layer
        self.cameras: list[tuple] = []
        self.frames = 0
        self.updates = 0
        self.written_surfels: dict[int, tuple] = {}  # chunk id -> signature of the surfels its prim holds
        self.ground_truth = ground_truth
        self.visibility = None
        self.last_frame: Frame | None = None  # for the picture of the surfel render beside its input
        self.held_out_view = held_out_view  # the source's view between two mapped frames (summary_views)
        self.viewer = open_run_logger(cfg, self.folder, reconstructor, self.up_axis)  # output.viewer/record, or None
        if ground_truth is not None:
            gt_points = sample_surface(*ground_truth, GT_SAMPLES, seed=0)
            self.visibility = VisibilityTracker(gt_points, device=reconstructor.device)
        if state is not None:
            self._load_state_dict(state)

    @property
    def up_axis(self) -> str:
        """The world's up axis in the outputs, "Z" or "Y"."""
        return self.writer.up_axis if self.writer is not None else "Z"

    def after_frame(self, frame: Frame, delta: MeshDelta):
        """A frame was mapped and `delta` is what the mesh update during its step changed."""
        self.frames += 1
        self.last_frame = frame
        self.after_update(delta)
        self.cameras.append((frame.index, frame.T_wc, frame.K, frame.width, frame.height))
        if self.visibility is not None:
            self.visibility.observe(frame.depth, frame.K, frame.T_wc)
        if self.writer is not None and self.frames % self.cfg.output.layer_every == 0:
            self._write_layer()
        if self.viewer is not None:
            self.viewer.log_frame(frame)

    def after_update(self, delta: MeshDelta):
        """The chunks `delta` changed go into the next layer (and to the viewer)."""
        if self.viewer is not None:
            self.viewer.mesh_changed(delta)
        for cid in (*delta.added, *delta.changed):
            self.changed.add(cid)
            self.removed.discard(cid)
        for cid in delta.removed:
            self.removed.add(cid)
            self.changed.discard(cid)

    def _surfels_by_chunk(self) -> dict[int, SurfelCloud]:
        """The surfels of every chunk whose surfels changed since its last layer (an empty cloud where all
        were pruned, which hides the old prim), keyed by chunk id. Chunks that did not change, frozen ones
        above all, are not written again."""
        cloud = self.rec.surfels()
        ids = self.rec.store.chunk_ids_at(cloud.positions)
        order = np.argsort(ids, kind="stable")
        chunk_ids, starts = np.unique(ids[order], return_index=True)
        out = {}
        signatures = {}
        for cid, part in zip(chunk_ids.tolist(), np.split(order, starts[1:])):
            chunk = cloud.subset(part)
            # count and coordinate sums: any surfel added, pruned, moved or recoloured changes them (the colour's
            # sum takes in its view-dependent coefficients)
            shown = chunk.colors.astype(np.float64).sum()
            if chunk.sh_rest is not None:
                shown += chunk.sh_rest.astype(np.float64).sum()
            signatures[cid] = (len(part), float(chunk.positions.astype(np.float64).sum()), float(shown))
            if self.written_surfels.get(cid) != signatures[cid]:
                out[cid] = chunk
        for cid in set(self.written_surfels) - set(signatures):
            out[cid] = cloud.subset(np.zeros(0, np.int64))
        self.written_surfels = signatures
        return out

    def state_dict(self) -> dict[str, np.ndarray]:
        """What a resumed run needs to go on writing the same stage: the layers and cameras on it, the cameras and
        chunks waiting for the next layer, what was written of the surfels, the ground truth seen so far."""
        ids = np.array(sorted(self.written_surfels), np.int64)
        seen = self.visibility.seen.numpy().astype(np.uint8) if self.visibility is not None else np.zeros(0, np.uint8)
        writer = self.writer
        return {"frames": np.array(self.frames), "updates": np.array(self.updates),
                "changed": np.array(sorted(self.changed), np.int64),
                "removed": np.array(sorted(self.removed), np.int64),
                "written_surfel_chunks": ids,
                "written_surfel_signatures": np.array([self.written_surfels[i] for i in ids.tolist()],
                                                      np.float64).reshape(-1, 3),
                "visibility_seen": seen,
                "layers": np.array(json.dumps(writer.layers if writer is not None else {})),
                **_camera_arrays("pending_cameras", self.cameras),
                **_camera_arrays("stage_cameras", writer.cameras if writer is not None else [])}

    def _load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self.frames, self.updates = int(d["frames"]), int(d["updates"])
        self.changed = {int(c) for c in d["changed"]}
        self.removed = {int(c) for c in d["removed"]}
        self.written_surfels = {int(c): (int(sig[0]), float(sig[1]), float(sig[2]))
                                for c, sig in zip(d["written_surfel_chunks"], d["written_surfel_signatures"])}
        if self.visibility is not None and len(d["visibility_seen"]):
            self.visibility.seen.assign(d["visibility_seen"].astype(np.int32))
        self.cameras = _cameras_from_arrays(d, "pending_cameras")

    def _write_layer(self, margin: MeshChunk | None = None):
        store = self.rec.store
        chunks = store.chunks(sorted(self.changed))  # one read-back for all of them
        self.writer.write_update(self.updates, chunks, sorted(self.removed), self._surfels_by_chunk(), self.cameras,
                                 margin=margin)
        self.updates += 1
        self.changed, self.removed = set(), set()
        self.cameras = []

    def finish(self) -> dict:
        """Write the final outputs; returns summary entries (files written, accuracy where known)."""
        from .export import write_mesh, write_surfels_ply

        written = []
        store = self.rec.store
        finished = store.finished_mesh()
        vertices, faces, normals, colors = finished.arrays()
        if self.writer is not None:  # the chunks' faces come first; the rest go to the margin prim
            self._write_layer(margin=_faces_from(vertices, faces, normals, colors, finished.stored_faces))
            written.append(str(self.writer.finish(flatten=self.cfg.output.flatten)))
        if self.cfg.output.ply:
            written.append(str(write_mesh(self.folder / "mesh.ply", vertices, faces, normals, colors)))
            written.append(str(write_surfels_ply(self.folder / "surfels.ply", self.rec.surfels())))
        if self.viewer is not None:
            self.viewer.finish(finished)
            self.viewer.close()
            written.append(str(self.folder / RECORDING_NAME))
        summary = {"outputs": written, "usd_layers": self.updates, "hole_triangles": finished.hole_faces,
                   "margin_triangles": finished.margin_faces}
        if self.ground_truth is not None and len(faces):
            seen = self.visibility.visible_points()
            summary.update(mesh_metrics(vertices, faces, *self.ground_truth, gt_points=seen,
                                        device=self.rec.device))
            summary["ground_truth_seen_fraction"] = len(seen) / GT_SAMPLES
        picture = self._write_summary_png(vertices, faces)
        if picture is not None:
            written.append(str(picture))
        return summary

    def _write_summary_png(self, vertices, faces) -> Path | None:
        """summary.png, or None with a warning on stderr where it cannot be drawn (no working VTK/OpenGL):
        a picture is never worth losing the run's other outputs."""
        try:
            from .pictures import write_summary_png

            views = self.summary_views()
            return write_summary_png(self.folder / SUMMARY_PNG, vertices, faces, ground_truth=self.ground_truth,
                                     views=views, size=SUMMARY_PANEL_SIZE,
                                     up=(0, 0, 1) if self.up_axis == "Z" else (0, 1, 0),
                                     device=self.rec.device, title=f"{self.cfg.name}: {self.frames} frames")
        except Exception as err:  # noqa: BLE001 - any rendering failure (VTK, OpenGL, fonts) only costs the picture
            print(f"warpgs: warning: could not draw {SUMMARY_PNG}: {type(err).__name__}: {err}", file=sys.stderr)
            return None

    def summary_views(self) -> list[tuple[str, np.ndarray]]:
        """The pictures of summary.png beside the mesh: the last input frame and the surfel render of its pose,
        and where the source has one, a held-out view between that frame and the one mapped before beside the
        render of its pose (with its PSNR): how the map looks between the views it was fitted to."""
        frame = self.last_frame
        if frame is None:
            return []
        rgb, _ = self.rec.render(frame.T_wc, frame.K, frame.width, frame.height)
        views = [(f"input frame {frame.index}", frame.rgb), ("surfel render of its pose", rgb)]
        held_out = self.held_out_view(frame.index) if self.held_out_view is not None else None
        if held_out is not None:
            title, view = held_out
            rgb, _ = self.rec.render(view.T_wc, view.K, view.width, view.height)
            views += [(title, view.rgb), (f"surfel render of it ({psnr(np.clip(rgb, 0, 1), view.rgb):.1f} dB)", rgb)]
        return views


def _camera_arrays(prefix: str, cameras) -> dict[str, np.ndarray]:
    """(frame index, T_wc, K, width, height) tuples as arrays under `prefix/` (the inverse of
    _cameras_from_arrays)."""
    cameras = list(cameras)
    return {f"{prefix}/index": np.array([c[0] for c in cameras], np.int64),
            f"{prefix}/T_wc": np.array([c[1] for c in cameras], np.float64).reshape(-1, 4, 4),
            f"{prefix}/K": np.array([c[2] for c in cameras], np.float64).reshape(-1, 3, 3),
            f"{prefix}/size": np.array([(c[3], c[4]) for c in cameras], np.int64).reshape(-1, 2)}


def _cameras_from_arrays(d: dict[str, np.ndarray], prefix: str) -> list[tuple]:
    return [(int(i), T, K, int(w), int(h)) for i, T, K, (w, h) in
            zip(*(d[f"{prefix}/{name}"] for name in ("index", "T_wc", "K", "size")))]


def _faces_from(vertices, faces, normals, colors, first: int) -> MeshChunk:
    """faces[first:] with only the vertices they use."""
    used, local = np.unique(faces[first:], return_inverse=True)
    return MeshChunk(vertices[used], local.reshape(-1, 3).astype(np.int32), normals[used], colors[used])
