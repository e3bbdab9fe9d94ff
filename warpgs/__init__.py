"""warpgs: online scene reconstruction from posed RGB-D streams with Gaussian surfels on NVIDIA Warp."""

__version__ = "0.1.0"
