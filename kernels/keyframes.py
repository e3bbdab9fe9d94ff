"""Colour images stored as 8-bit values (past keyframes in host memory) and back."""

import warp as wp


@wp.kernel
def pack_rgb8(rgb: wp.array(dtype=wp.vec3), out: wp.array2d(dtype=wp.uint8)):
    """Colours in [0, 1] to the nearest of 256 levels per channel (outside [0, 1]: clamped)."""
    i = wp.tid()
    c = rgb[i]
    for k in range(3):
        out[i, k] = wp.uint8(wp.clamp(wp.round(c[k] * 255.0), 0.0, 255.0))


@wp.kernel
def unpack_rgb8(packed: wp.array2d(dtype=wp.uint8), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = wp.vec3(float(packed[i, 0]), float(packed[i, 1]), float(packed[i, 2])) / 255.0
