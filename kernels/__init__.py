"""Warp kernels and @wp.func helpers only: no I/O, no host logic, no global state.

Installed as `warpgs.kernels`; one Warp module per file, compiled at the first launch of any of its kernels.

Each kernel module is named after the host module that launches its kernels (warpgs/<stage>/<name>.py), and
host code imports it under one alias, the module's name with `_kernels` after it:

    from ..kernels import splat as splat_kernels          # in warpgs/mapping/splat.py
    from warpgs.kernels import splat as splat_kernels     # in tests and tools

so a launch names both the module and the kernel (`splat_kernels.rasterize_tiles`) and never reads as a host
name or a config section (`mapping.x` is a setting). Kernel modules take one another's @wp.func helpers by
name (`from .splat import listed_pixel`), as Warp code calls them.

Where a host module launches kernels of another's module, or a kernel module has more than one host:
  splat, splat_grad  mapping/splat.py (forward and backward); `splat.gather` also compacts the per-surfel
                     arrays of mapping/surfels.py and mapping/per_surfel.py
  losses             mapping/fitting.py, the optimisation loop: the loss terms and their gradients
  mesh_store         meshing/mesh_store.py; its slot flags and face states are read by the kernels and hosts
                     of the store's parts too (chunk_ids, mesh_seam, mesh_views)
  triangulate        meshing/triangulate.py; meshing/mesh_store.py selects faces by state with `flag_state`
  knn                points/knn.py; meshing/triangulate.py queries the neighbours of its sites directly
  raycast            sources/raycast.py; sources/synthetic.py shades the hits

kernels/remesh.py is the one module over 500 lines: its kernels are the steps of one remeshing iteration
(split, collapse, flip, smooth, project, fold check) and share its claim scheme and its topology helpers.
"""
