"""Settings given beside a scene file: the command line's options, `--set SECTION.KEY=VALUE`, and
`load_config(path, overrides)`. Each is put into the file's data under its dotted key before the data is validated,
so a bad option gets the same checks and messages as a bad entry in the file."""

from __future__ import annotations

import argparse
import copy
from collections.abc import Mapping
from typing import Any

from .errors import ConfigError

__all__ = ["apply_overrides", "setting_argument", "SET_HELP"]

SET_HELP = ("override a scene-file setting (VALUE read as YAML), e.g. --set mapping.pixels_per_iteration=40000; "
            "may be repeated")


def apply_overrides(data: dict, overrides: Mapping[str, Any], file: str) -> dict:
    """A copy of scene-file data with every dotted key of `overrides` ('source.max_frames', 'device') set to its
    value, the sections on the way made where the file has none. ConfigError naming the key where the file holds
    a value, not a section, on its way."""
    data = copy.deepcopy(data)
    for dotted, value in overrides.items():
        *sections, key = dotted.split(".")
        node = data
        for depth, name in enumerate(sections):
            if node.get(name) is None:  # absent, or written as an empty section
                node[name] = {}
            node = node[name]
            if not isinstance(node, dict):
                raise ConfigError(file, ".".join(sections[:depth + 1]), f"is no section, so {dotted} cannot be set")
        node[key] = value
    return data


def setting_argument(text: str) -> tuple[str, Any]:
    """An argparse `type` for --set: 'section.key=value' as ('section.key', value), the value read as YAML (the
    config validates it)."""
    import yaml

    name, sep, value = text.partition("=")
    parts = name.strip().split(".")
    if not sep or len(parts) < 2 or not all(parts):
        raise argparse.ArgumentTypeError(f"{text!r} is not SECTION.KEY=VALUE")
    try:
        return ".".join(parts), yaml.safe_load(value)
    except yaml.YAMLError:
        raise argparse.ArgumentTypeError(f"{text!r}: the value is not YAML") from None
