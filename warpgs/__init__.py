"""warpgs: online scene reconstruction from posed RGB-D streams with Gaussian surfels on NVIDIA Warp.

    import warpgs
    cfg = warpgs.load_config("scenes/room.yaml")
    rec = warpgs.Reconstructor(cfg, device="auto")
    for frame in warpgs.open_source(cfg.source, device=rec.device):
        delta = rec.step(frame)              # MeshDelta: chunk ids added / changed / removed
    mesh = rec.mesh()                        # wp.Mesh for wp.mesh_query_point / wp.mesh_query_ray
    rgb, depth = rec.render(T_wc, K, width, height)

The public names are loaded on first use (module `__getattr__`), so `import warpgs` neither imports
Warp, USD or pyvista nor initialises Warp. See docs/API.md for units and conventions.
"""

from __future__ import annotations

import importlib
from pathlib import Path

__version__ = "0.1.0"

# kernels/ and scenes/ sit beside this folder in a source checkout and install as warpgs.kernels and
# warpgs.scenes. Imported from a checkout (python -m warpgs.run in the repository, installed or not),
# the subpackages are found there.
_checkout = Path(__file__).resolve().parent.parent
if not (Path(__file__).parent / "kernels").is_dir() and (_checkout / "kernels" / "__init__.py").is_file() \
        and (_checkout / "pyproject.toml").is_file():
    __path__.append(str(_checkout))

# public name -> module (relative to this package) that defines it
_EXPORTS = {
    "Reconstructor": "api",
    "RerunLogger": "io.viewer",
    "MeshDelta": "meshing.mesh_delta",
    "Config": "config",
    "load_config": "config",
    "config_from_dict": "config",
    "Frame": "sources.frame",
    "open_source": "sources",
    "SurfelCloud": "arrays",
    "MeshChunk": "arrays",
    "WarpgsError": "errors",
    "ConfigError": "errors",
    "DataError": "errors",
    "FrameError": "errors",
}

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'warpgs' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
