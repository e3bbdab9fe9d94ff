"""Built-in procedural scenes and their scene files, installed as `warpgs.scenes`.

`get_scene(name, seed)` builds a Scene (analytic primitives, triangle mesh, textures, default camera and
trajectory); `scenes/<name>.yaml` is the scene file shipped for it. `random` is a family of rooms, one per
seed (warpgs.scenes.random_room); the other scenes are the same for every seed.
"""

from __future__ import annotations

import functools

from .random_room import random_room
from .rooms import SCENES, fixed_scene
from .scene import DEFAULT_CAMERA, Scene

__all__ = ["scene_names", "get_scene", "random_room", "Scene", "DEFAULT_CAMERA", "RANDOM"]

RANDOM = "random"  # the scene name of the random_room family


def scene_names() -> list[str]:
    """Names of the built-in procedural scenes (what `source.scene` of a synthetic source accepts)."""
    return sorted([*SCENES, RANDOM])


def get_scene(name: str, seed: int = 0) -> Scene:
    """The built-in scene `name` (for `random`, the room of `seed`), built once per process and shared: treat
    it as read-only. Raises KeyError for an unknown name (scene files are checked against scene_names() on
    load) and ValueError for a seed random_room does not take."""
    if name == RANDOM:
        return _random_room(seed)
    if name not in SCENES:
        raise KeyError(f"unknown synthetic scene {name!r}; built-in scenes: {', '.join(scene_names())}")
    return fixed_scene(name)


@functools.cache
def _random_room(seed: int) -> Scene:
    return random_room(seed)
