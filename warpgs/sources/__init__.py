"""Frames: the `Frame` type, the readers of recorded sequences behind it, and synthetic frames ray cast from a
scene's mesh. `open_source(config)` picks the reader for `config.type`."""

from __future__ import annotations

import importlib

from ..config import SourceConfig
from .base import FrameSource

__all__ = ["FrameSource", "open_source"]

# type -> (module, class); modules are imported only when used, so a reader's dependencies stay lazy.
_READERS = {
    "synthetic": ("synthetic", "SyntheticSource"),
    "replica": ("replica", "ReplicaSource"),
    "tum": ("tum", "TumSource"),
    "redwood": ("redwood", "RedwoodSource"),
    "scannetpp": ("scannetpp", "ScannetppSource"),
}


def open_source(config: SourceConfig, device=None) -> FrameSource:
    """The frame source for a validated SourceConfig. `device` is used by sources that render (synthetic)."""
    module, cls = _READERS[config.type]
    reader = getattr(importlib.import_module(f".{module}", __name__), cls)
    return reader(config, device=device) if config.type == "synthetic" else reader(config)
