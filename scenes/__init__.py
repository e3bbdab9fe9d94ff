"""Built-in procedural scenes and their scene files, installed as `warpgs.scenes`."""

from pathlib import Path

__all__ = ["scene_names"]


def scene_names() -> list[str]:
    """Names of the built-in scenes: every scene file shipped beside this module."""
    return sorted(p.stem for p in Path(__file__).parent.glob("*.yaml"))
