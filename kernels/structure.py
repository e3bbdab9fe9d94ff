"""The structural term of the colour loss: lambda_ssim (1 - SSIM), SSIM averaged over the pixels and channels of a
whole render, and its gradient with respect to the rendered colours.

SSIM at pixel q and channel c, from Gaussian-window moments of the render x and the target y (zero outside the
image, so that the window's adjoint is the same window):
  S = (2 mx my + C1)(2 sxy + C2) / ((mx^2 + my^2 + C1)(sx + sy + C2)),  sx = E[x^2] - mx^2,  sxy = E[xy] - mx my.
With the moments mx, E[x^2], E[xy] as S's variables, dL/dx_p = sum_q w(q - p) (dL/dmx_q + 2 x_p dL/dE[x^2]_q
+ y_p dL/dE[xy]_q): the same window filters the three partial maps, then one pass per pixel combines them.
Every pass is a separable filter along rows or columns of per-pixel vectors (`blur_rows`, `blur_columns`).
"""

from typing import Any

import warp as wp

__all__ = ["Moments", "Partials", "LOSS_SSIM", "moments", "blur_rows", "blur_columns", "ssim_partials",
           "ssim_color_grad"]

Moments = wp.types.vector(length=15, dtype=float)
"""Per pixel: mx, my, E[x^2], E[y^2], E[xy] of each of the three channels (5 c + j)."""
Partials = wp.types.vector(length=9, dtype=float)
"""Per pixel: dL/dmx, dL/dE[x^2], dL/dE[xy] of each of the three channels (3 c + j)."""
LOSS_SSIM = wp.constant(5)


@wp.kernel(enable_backward=False)
def moments(color: wp.array(dtype=wp.vec3), target: wp.array(dtype=wp.vec3), out: wp.array(dtype=Moments)):
    """The per-pixel products the window averages into the moments."""
    i = wp.tid()
    x = color[i]
    y = target[i]
    m = Moments()
    for c in range(3):
        m[5 * c + 0] = x[c]
        m[5 * c + 1] = y[c]
        m[5 * c + 2] = x[c] * x[c]
        m[5 * c + 3] = y[c] * y[c]
        m[5 * c + 4] = x[c] * y[c]
    out[i] = m


@wp.kernel(enable_backward=False)
def blur_rows(width: int, taps: wp.array(dtype=float), src: wp.array(dtype=Any), dst: wp.array(dtype=Any)):
    """dst = src filtered along each image row by the (odd, symmetric) taps, zero outside the image."""
    i = wp.tid()
    x = i % width
    r = (taps.shape[0] - 1) // 2
    lo = wp.max(0, r - x)  # the taps that fall inside the image
    hi = wp.min(taps.shape[0], width - x + r)
    s = src[i] * 0.0
    for t in range(lo, hi):
        s += taps[t] * src[i + t - r]
    dst[i] = s


@wp.kernel(enable_backward=False)
def blur_columns(width: int, height: int, taps: wp.array(dtype=float), src: wp.array(dtype=Any),
                 dst: wp.array(dtype=Any)):
    """dst = src filtered along each image column by the (odd, symmetric) taps, zero outside the image."""
    i = wp.tid()
    y = i // width
    r = (taps.shape[0] - 1) // 2
    lo = wp.max(0, r - y)
    hi = wp.min(taps.shape[0], height - y + r)
    s = src[i] * 0.0
    for t in range(lo, hi):
        s += taps[t] * src[i + (t - r) * width]
    dst[i] = s


for _dtype in (Moments, Partials):
    wp.overload(blur_rows, {"src": wp.array(dtype=_dtype), "dst": wp.array(dtype=_dtype)})
    wp.overload(blur_columns, {"src": wp.array(dtype=_dtype), "dst": wp.array(dtype=_dtype)})


@wp.kernel(enable_backward=False)
def ssim_partials(
    stats: wp.array(dtype=Moments),
    c1: float,
    c2: float,
    weight: float,
    loss: wp.array(dtype=float),
    partials: wp.array(dtype=Partials),
):
    """From the windowed moments: adds weight (1 - S) of each channel into loss[LOSS_SSIM] and writes
    d(weight (1 - S))/d(mx, E[x^2], E[xy])."""
    i = wp.tid()
    m = stats[i]
    p = Partials()
    total = float(0.0)
    for c in range(3):
        mx = m[5 * c + 0]
        my = m[5 * c + 1]
        sx = m[5 * c + 2] - mx * mx
        sy = m[5 * c + 3] - my * my
        sxy = m[5 * c + 4] - mx * my
        a1 = 2.0 * mx * my + c1
        a2 = 2.0 * sxy + c2
        b1 = mx * mx + my * my + c1
        b2 = sx + sy + c2
        s = a1 * a2 / (b1 * b2)
        total += 1.0 - s
        # the loss is -weight S: each partial is -weight dS/d(variable)
        d_mx = 2.0 * my * (a2 - a1) / (b1 * b2) - s * 2.0 * mx * (1.0 / b1 - 1.0 / b2)
        d_exx = -s / b2
        d_exy = 2.0 * a1 / (b1 * b2)
        p[3 * c + 0] = -weight * d_mx
        p[3 * c + 1] = -weight * d_exx
        p[3 * c + 2] = -weight * d_exy
    partials[i] = p
    wp.atomic_add(loss, LOSS_SSIM, weight * total)


@wp.kernel(enable_backward=False)
def ssim_color_grad(
    color: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    windowed: wp.array(dtype=Partials),
    grad_color: wp.array(dtype=wp.vec3),
):
    """Adds the term's gradient to grad_color, from the window-filtered partials."""
    i = wp.tid()
    x = color[i]
    y = target[i]
    w = windowed[i]
    g = wp.vec3(0.0)
    for c in range(3):
        g[c] = w[3 * c + 0] + 2.0 * x[c] * w[3 * c + 1] + y[c] * w[3 * c + 2]
    grad_color[i] = grad_color[i] + g
