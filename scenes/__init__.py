"""Built-in procedural scenes and their scene files, installed as `warpgs.scenes`.

`get_scene(name)` builds a Scene (analytic primitives, triangle mesh, textures, default camera and
trajectory); `scenes/<name>.yaml` is the scene file shipped for it.
"""

from __future__ import annotations

import functools

from .rooms import SCENES
from .scene import DEFAULT_CAMERA, Scene

__all__ = ["scene_names", "get_scene", "Scene", "DEFAULT_CAMERA"]


def scene_names() -> list[str]:
    """Names of the built-in procedural scenes (what `source.scene` of a synthetic source accepts)."""
    return sorted(SCENES)


@functools.cache
def get_scene(name: str) -> Scene:
    """The built-in scene `name`, built once per process and shared: treat it as read-only.
    Raises KeyError for an unknown name (scene files are checked against scene_names() on load)."""
    if name not in SCENES:
        raise KeyError(f"unknown synthetic scene {name!r}; built-in scenes: {', '.join(scene_names())}")
    return SCENES[name]()
