"""Warp kernels and @wp.func helpers only: no I/O, no host logic, no global state.

Installed as `warpgs.kernels`; one Warp module per file, compiled at the first launch of any of its kernels.
"""
