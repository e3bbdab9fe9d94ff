"""Warp kernels and @wp.func helpers only: no I/O, no host logic, no global state.

Installed as `warpgs.kernels`. Import every kernel module before the first launch of any of them
(`warpgs.kernels.load_all()`), because adding a kernel to a module after its first launch recompiles it.
"""
