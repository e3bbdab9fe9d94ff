"""Kernels of the training-view quality figures: a frame's squared colour error and its depth-error histogram,
summed on the device so that tracking them costs no host copy of the images."""

import warp as wp

__all__ = ["accumulate_view_errors", "add_frame_psnr", "error_bin"]


@wp.func
def error_bin(err: float, edges: wp.array(dtype=wp.float64), log_first: wp.float64, log_step: wp.float64) -> int:
    """The index numpy.searchsorted(edges, err) gives (side 'left'), for log-spaced `edges` (log10 of the first
    edge, and of the ratio between neighbours): a guess from the logarithm, corrected against the edges
    themselves so that rounding never moves a value across one."""
    n = edges.shape[0]
    e = wp.float64(err)
    guess = int(0)
    if e > edges[0]:
        guess = wp.min(int(wp.ceil((wp.log10(e) - log_first) / log_step)), n)
    while guess > 0 and edges[guess - 1] >= e:
        guess -= 1
    while guess < n and edges[guess] < e:
        guess += 1
    return guess


@wp.kernel(enable_backward=False)
def accumulate_view_errors(
    rendered_rgb: wp.array(dtype=wp.vec3),
    rendered_depth: wp.array(dtype=float),
    rgb: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    edges: wp.array(dtype=wp.float64),
    log_first: wp.float64,
    log_step: wp.float64,
    squared_error: wp.array(dtype=wp.float64),
    depth_error: wp.array(dtype=wp.float64),
    histogram: wp.array(dtype=wp.int64),
    threads: int,
):
    """Thread t sums pixels t, t + T, t + 2T, ... (T threads; neighbours read neighbours, and one atomic per
    thread instead of per pixel): the squared error of the rendered colour clamped to [0, 1] into
    squared_error[0]; where both the render and the sensor have depth, the absolute depth error into
    depth_error[0] and one count into its bin of `histogram` (error_bin; log_first and log_step: see there)."""
    t = wp.tid()
    se = wp.float64(0.0)
    de = wp.float64(0.0)
    for i in range(t, rgb.shape[0], threads):
        c = rendered_rgb[i]
        d = wp.vec3(wp.clamp(c[0], 0.0, 1.0), wp.clamp(c[1], 0.0, 1.0), wp.clamp(c[2], 0.0, 1.0)) - rgb[i]
        se += wp.float64(wp.dot(d, d))
        if rendered_depth[i] > 0.0 and depth[i] > 0.0:
            err = wp.abs(rendered_depth[i] - depth[i])
            de += wp.float64(err)
            wp.atomic_add(histogram, error_bin(err, edges, log_first, log_step), wp.int64(1))
    wp.atomic_add(squared_error, 0, se)
    wp.atomic_add(depth_error, 0, de)


@wp.kernel(enable_backward=False)
def add_frame_psnr(squared_error: wp.array(dtype=wp.float64), values: int, psnr_sum: wp.array(dtype=wp.float64)):
    """One thread: adds the PSNR of the frame whose squared error was summed over `values` colour values (data
    range 1, the error floored at 1e-12) to psnr_sum[0], and clears the sum for the next frame."""
    mse = wp.max(squared_error[0] / wp.float64(values), wp.float64(1e-12))
    psnr_sum[0] += wp.float64(10.0) * wp.log10(wp.float64(1.0) / mse)
    squared_error[0] = wp.float64(0.0)
