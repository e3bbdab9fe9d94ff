"""What the mesh store hands out: which chunks an update touched (MeshDelta), and the finished mesh a run
writes (FinishedMesh)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FinishedMesh", "MeshDelta"]


@dataclass
class FinishedMesh:
    """The mesh as a run writes it (`MeshStore.finished_mesh`): `faces` holds the stored faces, then
    `hole_faces` faces closing small holes, then `margin_faces` faces of the boundary margin; the vertices
    (V, 3), normals and colours are those the faces use, stored ones first."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    hole_faces: int
    margin_faces: int

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.vertices, self.faces, self.normals, self.colors

    @property
    def stored_faces(self) -> int:
        """How many of the faces, the first ones, are the store's own."""
        return len(self.faces) - self.hole_faces - self.margin_faces


@dataclass
class MeshDelta:
    """Chunk ids touched by one update: added (became non-empty), changed (faces or vertex positions
    changed), removed (became empty). Fetch the content with `MeshStore.chunk(id)`."""

    added: list[int] = field(default_factory=list)
    changed: list[int] = field(default_factory=list)
    removed: list[int] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.added or self.changed or self.removed)

    def then(self, later: MeshDelta) -> MeshDelta:
        """This delta followed by `later`, as one delta from the state before this one to the state after
        `later`. A chunk removed last is removed, even one this delta added: what a consumer of the two deltas
        in turn would have done (RunOutputs hides it in the next layer)."""
        out, mine, theirs = MeshDelta(), self._ids(), later._ids()
        for cid in sorted(mine | theirs):
            first = self if cid in mine else later  # the first delta that knows the chunk ...
            last = later if cid in theirs else self  # ... and the last
            before = cid not in first.added  # existed before the first
            after = cid not in last.removed  # exists after the last
            if not after:
                out.removed.append(cid)
            elif before:
                out.changed.append(cid)
            else:
                out.added.append(cid)
        return out

    def _ids(self) -> set[int]:
        return {*self.added, *self.changed, *self.removed}
