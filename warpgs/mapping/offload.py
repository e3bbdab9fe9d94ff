"""Bounded memory on long scans: frozen surfels leave the device for host memory, and host memory for disk.

    offload = SurfelOffload(device_budget_mb=2000, host_budget_mb=8000, spill_folder=out / "spill")
    offload.before_step(mapper, frame.T_wc)   # bring back the regions near the camera, where they are rendered
    mapper.step(frame, points)
    offload.after_step(mapper, frame.T_wc)    # over the device budget: frozen regions far away leave the device

Frozen surfels take no optimisation step, so outside the camera's reach they only cost memory. When the live
surfel slots of the mapper would need more than `device_budget_mb` (every per-surfel array: parameters,
gradients, Adam moments, mapper state), whole frozen regions (cubes of `meshing.chunk_size`), farthest from the
camera first, move into a host store until the map is down to `LOW_WATER` of the budget. Past
`host_budget_mb` the host store's farthest regions go to disk, one .npz per region. A region whose centre
comes within `keep_radius` metres of the camera comes back to the device before the frame is mapped, so
revisited areas are rendered (and not filled with duplicate surfels); regions within `keep_radius` are never
moved out. Every row keeps all its per-surfel state (the stable id included), so a region comes back exactly.
`cloud()` gives every surfel off the device for export, `uids()` their ids (they stay in the mesh).

Checkpoints: `state_dict()` holds the host store and the names of the spilled files. A spilled file is never
rewritten, and one read back stays on disk until `drop_stale()` is called once a checkpoint that no longer
needs it has been written, so the files an earlier checkpoint names are still there if the run dies before the
next one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import warp as wp

from ..arrays import SurfelCloud
from ..cells import unique_cells
from ..io.checkpoint import read_checkpoint, write_checkpoint
from .surfels import FROZEN, PARAMETERS, Surfels

__all__ = ["SurfelOffload", "device_bytes_per_surfel", "LOW_WATER"]

LOW_WATER = 0.75  # fraction of the device budget the map is brought down to, so eviction is not per frame
_PARAMS = (*PARAMETERS, "flags")


def device_bytes_per_surfel(mapper) -> int:
    """Device bytes one surfel slot costs in `mapper`: parameters, gradients, Adam state and mapper state."""
    total = sum(wp.types.type_size_in_bytes(getattr(mapper.surfels, n).dtype) for n in _PARAMS)
    total += sum(wp.types.type_size_in_bytes(getattr(mapper.grads, n).dtype) for n in _PARAMS[:-1])
    for arrays in (mapper.optimizer.state, mapper.state):
        total += sum(wp.types.type_size_in_bytes(dtype) for dtype in arrays.specs.values())
    return total


def _rows(mapper, mask: np.ndarray) -> dict[str, np.ndarray]:
    """Host copies of every per-surfel array at the live slots where mask is true."""
    n = mapper.surfels.count
    rows = {f"surfels/{name}": getattr(mapper.surfels, name).numpy()[:n][mask] for name in _PARAMS}
    for prefix, arrays in (("adam", mapper.optimizer.state), ("state", mapper.state)):
        for name in arrays.specs:
            rows[f"{prefix}/{name}"] = getattr(arrays, name).numpy()[:n][mask]
    return rows


class SurfelOffload:
    """Keeps a mapper's device map under a budget by moving frozen regions to host memory and on to disk.

    device_budget_mb / host_budget_mb: MiB, None for no limit. spill_folder: where regions past the host budget
    go (needed when host_budget_mb is set). keep_radius: metres around the camera within which regions stay on
    (or return to) the device; about the sensor's range. region_size: metres, the mapper's freezing regions.
    """

    def __init__(self, *, device_budget_mb: float | None = None, host_budget_mb: float | None = None,
                 spill_folder: str | Path | None = None, keep_radius: float = 4.0, region_size: float = 1.0):
        if host_budget_mb is not None and spill_folder is None:
            raise ValueError("a host budget needs a spill_folder for the regions past it")
        self.device_budget = None if device_budget_mb is None else float(device_budget_mb) * 2**20
        self.host_budget = None if host_budget_mb is None else float(host_budget_mb) * 2**20
        self.spill_folder = None if spill_folder is None else Path(spill_folder)
        self.keep_radius = float(keep_radius)
        self.region_size = float(region_size)
        self._host: dict[tuple[int, int, int], dict[str, np.ndarray]] = {}  # region -> its rows
        # spilled file -> its region, and the ids of its rows. A region may have several files: surfels added
        # there while it was off the device leave it later on their own.
        self._disk: dict[Path, tuple[int, int, int]] = {}
        self._disk_uids: dict[Path, np.ndarray] = {}
        self._spills = 0  # spilled files written so far: each gets a new name
        self._stale: list[Path] = []  # spilled files read back that a checkpoint names, deleted by drop_stale()
        self._checkpointed = False  # a checkpoint names spilled files (drop_stale ran, or one was loaded)
        self.moved_out = 0  # surfels moved off the device so far (a region moved twice counts twice)
        self.over_budget = False  # the budget could not be met: everything left on the device is active or near

    # ---- where things are ---------------------------------------------------------------------------------------

    def host_bytes(self) -> int:
        return sum(a.nbytes for rows in self._host.values() for a in rows.values())

    def counts(self) -> dict[str, int]:
        """Surfels held off the device: in host memory and on disk."""
        return {"host": sum(len(r["state/uid"]) for r in self._host.values()),
                "disk": sum(len(u) for u in self._disk_uids.values())}

    def uids(self) -> np.ndarray:
        """Stable ids of every surfel off the device (they are still part of the map and of the mesh)."""
        parts = [r["state/uid"] for r in self._host.values()] + list(self._disk_uids.values())
        return np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)

    def cloud(self) -> SurfelCloud:
        """Every surfel off the device in natural units (the spilled ones are read back from disk)."""
        parts = list(self._host.values()) + [read_checkpoint(p) for p in self._disk]
        if not parts:
            return SurfelCloud(*(np.zeros((0, w), np.float32) for w in (3, 4, 3)), np.zeros(0, np.float32),
                               np.zeros((0, 3), np.float32))
        rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k.startswith("surfels/")}
        # Surfels.to_cloud's conversion, on a temporary host-only map
        tmp = Surfels(len(rows["surfels/means"]), device="cpu")
        tmp.append_params(**{n: rows[f"surfels/{n}"] for n in _PARAMS})
        return tmp.to_cloud()

    # ---- per frame ----------------------------------------------------------------------------------------------

    def _centres(self, keys) -> np.ndarray:
        return (np.asarray(list(keys), np.float64).reshape(-1, 3) + 0.5) * self.region_size

    def before_step(self, mapper, T_wc: np.ndarray) -> int:
        """Bring the regions within keep_radius of the camera back onto the device; returns surfels restored."""
        camera = np.asarray(T_wc, np.float64)[:3, 3]
        def is_near(key):
            return np.linalg.norm(self._centres([key])[0] - camera) <= self.keep_radius

        parts = [self._host.pop(k) for k in [k for k in self._host if is_near(k)]]
        parts += [self._read_spilled(p) for p in [p for p, k in self._disk.items() if is_near(k)]]
        if not parts:
            return 0
        rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        self._append(mapper, rows)
        return len(rows["state/uid"])

    def after_step(self, mapper, T_wc: np.ndarray) -> int:
        """Move frozen regions off the device while the map is over the device budget, then spill the host
        store to disk while it is over the host budget. Returns surfels moved off the device."""
        moved = self._evict(mapper, np.asarray(T_wc, np.float64)[:3, 3])
        self._spill(np.asarray(T_wc, np.float64)[:3, 3])
        return moved

    def _evict(self, mapper, camera: np.ndarray) -> int:
        n = mapper.surfels.count
        per_surfel = device_bytes_per_surfel(mapper)
        if self.device_budget is None or n * per_surfel <= self.device_budget:
            self.over_budget = False
            return 0
        target = int(LOW_WATER * self.device_budget / per_surfel)
        frozen = (mapper.surfels.flags.numpy()[:n] & FROZEN) != 0
        cells = np.floor(mapper.surfels.means.numpy()[:n] / self.region_size).astype(np.int64)
        keys, inverse, sizes = unique_cells(cells[frozen], return_counts=True)
        distance = np.linalg.norm(self._centres(keys) - camera, axis=1)
        chosen = np.zeros(len(keys), bool)
        remaining = n
        for r in np.argsort(-distance, kind="stable"):
            if remaining <= target or distance[r] <= self.keep_radius:
                break
            chosen[r] = True
            remaining -= sizes[r]
        self.over_budget = remaining * per_surfel > self.device_budget
        if not chosen.any():
            return 0
        out = np.zeros(n, bool)
        out[np.flatnonzero(frozen)[chosen[inverse.reshape(-1)]]] = True
        rows = _rows(mapper, out)
        region_of_row = cells[out]
        for r in np.flatnonzero(chosen):
            in_region = np.all(region_of_row == keys[r], axis=1)
            key = tuple(int(v) for v in keys[r])
            held = self._host.get(key)  # surfels of this region that left the device before stay with them
            self._host[key] = {k: v[in_region] if held is None else np.concatenate([held[k], v[in_region]])
                               for k, v in rows.items()}
        index = mapper.surfels.compact(~out)
        index_wp = wp.array(index.astype(np.int32), dtype=wp.int32, device=mapper.device)
        mapper.optimizer.state.compact(index_wp, len(index))
        mapper.state.compact(index_wp, len(index))
        self.moved_out += int(out.sum())
        return int(out.sum())

    def _spill(self, camera: np.ndarray):
        if self.host_budget is None or self.host_bytes() <= self.host_budget:
            return
        self.spill_folder.mkdir(parents=True, exist_ok=True)
        keys = list(self._host)
        for r in np.argsort(-np.linalg.norm(self._centres(keys) - camera, axis=1), kind="stable"):
            if self.host_bytes() <= LOW_WATER * self.host_budget:
                break
            key = keys[r]
            rows = self._host.pop(key)
            path = self.spill_folder / ("region_" + "_".join(str(v) for v in key) + f"_{self._spills}.npz")
            self._spills += 1
            write_checkpoint(path, rows)
            self._disk[path], self._disk_uids[path] = key, rows["state/uid"].copy()

    def _read_spilled(self, path: Path) -> dict[str, np.ndarray]:
        self._disk.pop(path)
        self._disk_uids.pop(path)
        rows = {k: v for k, v in read_checkpoint(path).items() if "/" in k}
        if self._checkpointed:
            self._stale.append(path)
        else:  # no checkpoint names it: a scan that never checkpoints keeps no stale files
            path.unlink(missing_ok=True)
        return rows

    def drop_stale(self) -> None:
        """Delete the spilled files read back since the last call: call it once a checkpoint is written. Until
        the first call (or a loaded checkpoint) files read back are deleted at once, as no checkpoint names them."""
        for path in self._stale:
            path.unlink(missing_ok=True)
        self._stale = []
        self._checkpointed = True

    def spilled_files(self) -> list[Path]:
        """Every spilled file on disk: the regions held there and those read back but kept for a checkpoint."""
        return sorted({*self._disk, *self._stale})

    def remove_spilled(self) -> None:
        """Delete every spilled file, and the spill folder if nothing else is in it: once no checkpoint names
        them (a finished run that keeps none). The regions on disk are lost, so only at the end of a run."""
        for path in self.spilled_files():
            path.unlink(missing_ok=True)
        self._disk, self._disk_uids, self._stale = {}, {}, []
        if self.spill_folder is not None and self.spill_folder.is_dir() and not any(self.spill_folder.iterdir()):
            self.spill_folder.rmdir()

    # ---- checkpoints --------------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The host store (its rows, region by region) and the spilled files, their regions and ids, flat arrays."""
        host = list(self._host)
        disk = list(self._disk)  # paths
        out = {"moved_out": np.array(self.moved_out), "spills": np.array(self._spills),
               "host_keys": np.asarray(host, np.int64).reshape(-1, 3),
               "host_sizes": np.array([len(self._host[k]["state/uid"]) for k in host], np.int64),
               "disk_keys": np.asarray([self._disk[p] for p in disk], np.int64).reshape(-1, 3),
               "disk_paths": np.array([str(p) for p in disk], dtype=str),
               "disk_sizes": np.array([len(self._disk_uids[p]) for p in disk], np.int64),
               "disk_uids": np.concatenate([self._disk_uids[p] for p in disk]) if disk else np.zeros(0, np.int32),
               "stale": np.array([str(p) for p in self._stale], dtype=str)}
        if host:
            for name in self._host[host[0]]:
                out[f"host/{name}"] = np.concatenate([self._host[k][name] for k in host])
        return out

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore what `state_dict` returned; DataError if a spilled file it names is gone."""
        from ..errors import DataError

        self.moved_out, self._spills = int(d["moved_out"]), int(d["spills"])
        self._checkpointed = True  # the checkpoint being loaded names its spilled files
        starts = np.concatenate([[0], np.cumsum(d["host_sizes"])]).astype(np.int64)
        fields = [k[len("host/"):] for k in d if k.startswith("host/")]
        self._host = {tuple(int(v) for v in key): {f: d[f"host/{f}"][starts[i]:starts[i + 1]].copy() for f in fields}
                      for i, key in enumerate(d["host_keys"])}
        starts = np.concatenate([[0], np.cumsum(d["disk_sizes"])]).astype(np.int64)
        self._disk, self._disk_uids = {}, {}
        for i, (key, path) in enumerate(zip(d["disk_keys"], d["disk_paths"])):
            path = Path(str(path))
            if not path.is_file():
                raise DataError(f"{path}: spilled surfels named by the checkpoint are missing")
            self._disk[path] = tuple(int(v) for v in key)
            self._disk_uids[path] = d["disk_uids"][starts[i]:starts[i + 1]].copy()
        self._stale = [Path(str(p)) for p in d["stale"]]

    @staticmethod
    def _append(mapper, rows: dict[str, np.ndarray]):
        """Append rows taken by `_rows` to the mapper's live surfels, with all their per-surfel state."""
        s = mapper.surfels
        start, m = s.count, len(rows["state/uid"])
        s.reserve(start + m)
        mapper.optimizer.sync_capacity()
        mapper.state.match(s.capacity, start)
        for name in _PARAMS:
            wp.copy(getattr(s, name), wp.array(rows[f"surfels/{name}"], dtype=getattr(s, name).dtype,
                                               device=mapper.device), dest_offset=start, count=m)
        s.count = start + m
        for prefix, arrays in (("adam", mapper.optimizer.state), ("state", mapper.state)):
            for name, dtype in arrays.specs.items():
                wp.copy(getattr(arrays, name), wp.array(rows[f"{prefix}/{name}"], dtype=dtype, device=mapper.device),
                        dest_offset=start, count=m)
