"""What every frame source provides: streaming iteration over validated frames."""

from __future__ import annotations

import abc
import bisect
import sys
from collections.abc import Iterator

import numpy as np

from ..config import SourceConfig
from ..errors import FrameError
from .frame import Frame, intrinsics_matrix

__all__ = ["FrameSource"]


class FrameSource(abc.ABC):
    """A sequence of posed RGB-D frames read lazily, one at a time.

    Subclasses index their dataset in `__init__` (file lists and poses only, never images) and
    implement `_count()` and `_load(i)`, which reads raw frame i alone; this class applies stride,
    max_frames, the intrinsics override, validation and the on_bad_frame policy.
    """

    def __init__(self, config: SourceConfig):
        self.config = config
        self.skipped: list[str] = []

    @abc.abstractmethod
    def _count(self) -> int:
        """Number of raw frames in the dataset, before stride and max_frames."""

    @abc.abstractmethod
    def _load(self, i: int) -> Frame:
        """Read raw frame i; raise FrameError for anything unreadable."""

    def ground_truth_mesh(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices Vx3 float64 metres, faces Fx3 int32) in the world frame, where the source knows it."""
        return None

    def _indices(self) -> range:
        idx = range(0, self._count(), self.config.stride)
        if self.config.max_frames is not None:
            idx = idx[: self.config.max_frames]
        return idx

    def __len__(self) -> int:
        return len(self._indices())

    def _override_intrinsics(self, frame: Frame) -> Frame:
        intr = self.config.intrinsics
        if intr is None:
            return frame
        if (intr.width, intr.height) != (frame.width, frame.height):
            raise FrameError(frame.index, frame.describe(),
                             f"image is {frame.width}x{frame.height} but source.intrinsics says {intr.width}x{intr.height}")
        frame.K = intrinsics_matrix(intr.fx, intr.fy, intr.cx, intr.cy)
        return frame

    def __iter__(self) -> Iterator[Frame]:
        return self.frames_after(-1)

    def held_out_view(self, last: int) -> tuple[str, Frame] | None:
        """A view of the scene that no mapped frame is, between dataset frame `last` and the mapped frame before
        it, with its title: the raw frame before `last` where the stride skips that one; None where every frame
        is mapped, `last` is the first, or that frame cannot be read. It shows how the map looks between the
        views it was fitted to."""
        if self.config.stride == 1 or last < 1:
            return None
        try:
            frame = self._override_intrinsics(self._load(last - 1)).validate(self.config.min_depth,
                                                                              self.config.max_depth)
        except FrameError:
            return None
        return f"held-out frame {frame.index}", frame

    def frames_after(self, last_index: int) -> Iterator[Frame]:
        """The frames whose dataset index is above `last_index` (a resumed run continues after its last mapped
        frame). Every reader loads any frame by its index from its file lists, so this seeks straight there:
        no frame before it is read or decoded."""
        indices = self._indices()
        for i in indices[bisect.bisect_right(indices, last_index):]:
            try:
                yield self._override_intrinsics(self._load(i)).validate(self.config.min_depth, self.config.max_depth)
            except FrameError as err:
                if self.config.on_bad_frame == "error":
                    raise
                self.skipped.append(str(err))
                print(f"warpgs: skipping {err}", file=sys.stderr)
