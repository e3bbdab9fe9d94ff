"""Checkpoints: the whole state of a run in one NumPy .npz file, written atomically.

A checkpoint is a flat mapping of names to NumPy arrays (nested parts are joined with '/', e.g.
`reconstructor/mapper/surfels/means`), plus `format` and `version` entries. Strings (JSON for small
structured values) are stored as 0-d unicode arrays, so loading never needs pickle.

The file is written under a temporary name in the same folder, flushed to disk and renamed over the old
checkpoint, so at any moment the file on disk is either the previous complete checkpoint or the new one.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from ..errors import DataError, WarpgsError
from .export import temporary_path

__all__ = ["CHECKPOINT_NAME", "CHECKPOINT_VERSION", "write_checkpoint", "read_checkpoint", "nest", "section"]

CHECKPOINT_NAME = "checkpoint.npz"
CHECKPOINT_VERSION = 4
_FORMAT = "warpgs-checkpoint"


def nest(prefix: str, state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The entries of `state` under `prefix/`."""
    return {f"{prefix}/{key}": value for key, value in state.items()}


def section(state: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """The entries under `prefix/`, with the prefix removed (the inverse of `nest`)."""
    head = prefix + "/"
    return {key[len(head):]: value for key, value in state.items() if key.startswith(head)}


def write_checkpoint(path: str | os.PathLike, state: dict[str, np.ndarray]) -> Path:
    """Write `state` (flat dict of arrays) to `path` atomically; returns the path."""
    path = Path(path)
    tmp = temporary_path(path)
    arrays = {key: np.asarray(value) for key, value in state.items()}
    arrays["format"] = np.array(_FORMAT)
    arrays["version"] = np.array(CHECKPOINT_VERSION)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        raise WarpgsError(f"{path}: cannot write the checkpoint: {err.strerror or err}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_checkpoint(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a checkpoint into memory; DataError if it is missing, unreadable, not a checkpoint or of
    another version."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: checkpoint does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            state = {key: data[key] for key in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise DataError(f"{path}: not a readable checkpoint ({err})") from None
    if str(state.get("format", "")) != _FORMAT:
        raise DataError(f"{path}: not a warpgs checkpoint")
    version = int(state.get("version", -1))
    if version != CHECKPOINT_VERSION:
        raise DataError(f"{path}: checkpoint version {version}, this warpgs reads version {CHECKPOINT_VERSION}; "
                        "start the run again without --resume")
    return state
