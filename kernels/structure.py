"""The structural term of the colour loss: lambda_ssim (1 - SSIM), SSIM averaged over the pixels and channels of a
whole render, and its gradient with respect to the rendered colours.

SSIM at pixel q and channel c, from Gaussian-window moments of the render x and the target y (zero outside the
image, so that the window's adjoint is the same window):
  S = (2 mx my + C1)(2 sxy + C2) / ((mx^2 + my^2 + C1)(sx + sy + C2)),  sx = E[x^2] - mx^2,  sxy = E[xy] - mx my.
With the moments mx, E[x^2], E[xy] as S's variables, dL/dx_p = sum_q w(q - p) (dL/dmx_q + 2 x_p dL/dE[x^2]_q
+ y_p dL/dE[xy]_q): the same window filters the three partial maps, then one pass per pixel combines them.
Every pass is a separable filter along rows or columns of a pixels x channels array (`blur_rows`, `blur_columns`).
"""

import warp as wp

__all__ = ["MOMENTS", "PARTIALS", "LOSS_SSIM", "moments", "blur_rows", "blur_columns", "ssim_partials",
           "ssim_color_grad"]

MOMENTS = 15
"""Per pixel: mx, my, E[x^2], E[y^2], E[xy] of each of the three channels."""
PARTIALS = 9
"""Per pixel: dL/dmx, dL/dE[x^2], dL/dE[xy] of each of the three channels."""
LOSS_SSIM = wp.constant(5)


@wp.kernel(enable_backward=False)
def moments(color: wp.array(dtype=wp.vec3), target: wp.array(dtype=wp.vec3), out: wp.array2d(dtype=float)):
    """The per-pixel products the window averages into the moments (layout: MOMENTS)."""
    i = wp.tid()
    x = color[i]
    y = target[i]
    for c in range(3):
        out[i, 5 * c + 0] = x[c]
        out[i, 5 * c + 1] = y[c]
        out[i, 5 * c + 2] = x[c] * x[c]
        out[i, 5 * c + 3] = y[c] * y[c]
        out[i, 5 * c + 4] = x[c] * y[c]


@wp.kernel(enable_backward=False)
def blur_rows(width: int, taps: wp.array(dtype=float), src: wp.array2d(dtype=float), dst: wp.array2d(dtype=float)):
    """dst = src filtered along each image row by the (odd, symmetric) taps, zero outside the image."""
    i, k = wp.tid()
    x = i % width
    r = (taps.shape[0] - 1) // 2
    s = float(0.0)
    for t in range(taps.shape[0]):
        xs = x + t - r
        if xs >= 0 and xs < width:
            s += taps[t] * src[i + t - r, k]
    dst[i, k] = s


@wp.kernel(enable_backward=False)
def blur_columns(width: int, height: int, taps: wp.array(dtype=float), src: wp.array2d(dtype=float),
                 dst: wp.array2d(dtype=float)):
    """dst = src filtered along each image column by the (odd, symmetric) taps, zero outside the image."""
    i, k = wp.tid()
    y = i // width
    r = (taps.shape[0] - 1) // 2
    s = float(0.0)
    for t in range(taps.shape[0]):
        ys = y + t - r
        if ys >= 0 and ys < height:
            s += taps[t] * src[i + (t - r) * width, k]
    dst[i, k] = s


@wp.kernel(enable_backward=False)
def ssim_partials(
    stats: wp.array2d(dtype=float),
    c1: float,
    c2: float,
    weight: float,
    loss: wp.array(dtype=float),
    partials: wp.array2d(dtype=float),
):
    """From the windowed moments (layout MOMENTS): adds weight (1 - S) of each channel into loss[LOSS_SSIM] and
    writes d(weight (1 - S))/d(mx, E[x^2], E[xy]) (layout PARTIALS)."""
    i = wp.tid()
    total = float(0.0)
    for c in range(3):
        mx = stats[i, 5 * c + 0]
        my = stats[i, 5 * c + 1]
        sx = stats[i, 5 * c + 2] - mx * mx
        sy = stats[i, 5 * c + 3] - my * my
        sxy = stats[i, 5 * c + 4] - mx * my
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
        partials[i, 3 * c + 0] = -weight * d_mx
        partials[i, 3 * c + 1] = -weight * d_exx
        partials[i, 3 * c + 2] = -weight * d_exy
    wp.atomic_add(loss, LOSS_SSIM, weight * total)


@wp.kernel(enable_backward=False)
def ssim_color_grad(
    color: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    windowed: wp.array2d(dtype=float),
    grad_color: wp.array(dtype=wp.vec3),
):
    """Adds the term's gradient to grad_color, from the window-filtered partials (layout PARTIALS)."""
    i = wp.tid()
    x = color[i]
    y = target[i]
    g = wp.vec3(0.0)
    for c in range(3):
        g[c] = windowed[i, 3 * c + 0] + 2.0 * x[c] * windowed[i, 3 * c + 1] + y[c] * windowed[i, 3 * c + 2]
    grad_color[i] = grad_color[i] + g
