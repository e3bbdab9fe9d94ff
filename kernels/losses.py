"""The mapping losses of the paper (eq. 4-7) and their hand-written gradients.

Image terms (per pixel, averaged over the image):  lambda_c |C - C_hat|_1 / 3  +  lambda_d |D - D_hat|
(over a sample of the image's tiles, scaled to estimate that average)
Surfel terms (per optimized surfel, averaged over them):
  plane   lambda_p |n_p . (mu - p)|          (eq. 5; p, n_p: the oriented point the surfel was made from)
  normal  lambda_n (1 - |n_g . n_p|)         (eq. 6; n_g: third column of the surfel's rotation)
  sparse  lambda_s (log a + log(1 - a))      (eq. 7; a = sigmoid(opacity logit))
Each kernel adds its loss into `loss[slot]` (for monitoring and convergence) and its gradient into the
optimizer's gradient arrays. Frozen surfels get neither. The surfel terms add into LOSS_STRIPES rows of partial
sums that `sum_loss_stripes` folds into `loss`: a hundred thousand surfels adding into the same three floats wait
for each other (on an H100, room at 1200x900: 0.44 ms an iteration, a fifth of it).
"""

import warp as wp

from .splat import listed_pixel

__all__ = ["image_loss_grad", "surfel_loss_grad", "sum_loss_stripes", "quat_third_column", "LOSS_COLOR", "LOSS_DEPTH",
           "LOSS_PLANE", "LOSS_NORMAL", "LOSS_SPARSE", "LOSS_STRIPES"]

LOSS_COLOR = wp.constant(0)
LOSS_DEPTH = wp.constant(1)
LOSS_PLANE = wp.constant(2)
LOSS_NORMAL = wp.constant(3)
LOSS_SPARSE = wp.constant(4)
LOSS_STRIPES = wp.constant(256)  # rows of the surfel terms' partial sums (surfel i adds into row i % LOSS_STRIPES)


@wp.func
def sign(x: float):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@wp.kernel(enable_backward=False)
def image_loss_grad(
    width: int,
    height: int,
    tile: int,
    tiles_x: int,
    tile_ids: wp.array(dtype=wp.int32),
    color: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    target_color: wp.array(dtype=wp.vec3),
    target_depth: wp.array(dtype=float),
    lambda_color: float,
    lambda_depth: float,
    inv_pixels: float,
    loss: wp.array(dtype=float),
    grad_color: wp.array(dtype=wp.vec3),
    grad_depth: wp.array(dtype=float),
):
    """L1 colour and depth residuals of one render on the pixels of the listed tiles (those the render wrote),
    each weighted by inv_pixels; depth only where both the render and the sensor have it."""
    i = listed_pixel(wp.tid(), tile_ids, tiles_x, tile, width, height)[3]
    if i < 0:
        return
    r = color[i] - target_color[i]
    wc = lambda_color * inv_pixels / 3.0
    grad_color[i] = wp.vec3(sign(r[0]), sign(r[1]), sign(r[2])) * wc
    wp.atomic_add(loss, LOSS_COLOR, wc * (wp.abs(r[0]) + wp.abs(r[1]) + wp.abs(r[2])))
    d = depth[i]
    t = target_depth[i]
    g = 0.0
    if d > 0.0 and t > 0.0:
        wd = lambda_depth * inv_pixels
        g = wd * sign(d - t)
        wp.atomic_add(loss, LOSS_DEPTH, wd * wp.abs(d - t))
    grad_depth[i] = g


@wp.func
def quat_third_column(q: wp.quat):
    """Third column of the rotation of the unit quaternion q (x, y, z, w): the surfel normal."""
    x = q[0]
    y = q[1]
    z = q[2]
    w = q[3]
    return wp.vec3(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


@wp.func
def quat_third_column_vjp(q: wp.quat, g: wp.vec3):
    """g^T d(third column)/dq for a unit quaternion q (x, y, z, w)."""
    x = q[0]
    y = q[1]
    z = q[2]
    w = q[3]
    return wp.quat(
        2.0 * (g[0] * z - g[1] * w) - 4.0 * g[2] * x,
        2.0 * (g[0] * w + g[1] * z) - 4.0 * g[2] * y,
        2.0 * (g[0] * x + g[1] * y),
        2.0 * (g[0] * y - g[1] * x),
    )


@wp.kernel(enable_backward=False)
def surfel_loss_grad(
    count: int,
    means: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.quat),
    opacity_logits: wp.array(dtype=float),
    flags: wp.array(dtype=wp.int32),
    frozen_bit: int,
    anchor_points: wp.array(dtype=wp.vec3),
    anchor_normals: wp.array(dtype=wp.vec3),
    lambda_plane: float,
    lambda_normal: float,
    lambda_sparse: float,
    inv_active: float,
    loss_stripes: wp.array2d(dtype=float),
    grad_means: wp.array(dtype=wp.vec3),
    grad_rotations: wp.array(dtype=wp.quat),
    grad_opacity_logits: wp.array(dtype=float),
):
    """Plane pulling, normal consistency and sparsity of every unfrozen surfel (rotations may be unnormalized); the
    terms' values go into loss_stripes (LOSS_STRIPES x the loss slots, see sum_loss_stripes)."""
    i = wp.tid()
    if i >= count or (flags[i] & frozen_bit) != 0:
        return
    row = i % LOSS_STRIPES
    n_p = anchor_normals[i]
    # eq. 5: pull the centre onto the oriented point's tangent plane
    offset = wp.dot(n_p, means[i] - anchor_points[i])
    wp_ = lambda_plane * inv_active
    grad_means[i] = grad_means[i] + n_p * (wp_ * sign(offset))
    wp.atomic_add(loss_stripes, row, LOSS_PLANE, wp_ * wp.abs(offset))
    # eq. 6: align the surfel normal with the point normal (either side)
    q = rotations[i]
    q_len = wp.length(q)
    qn = q / q_len
    n_g = quat_third_column(qn)
    c = wp.dot(n_g, n_p)
    wn = lambda_normal * inv_active
    g_unit = quat_third_column_vjp(qn, n_p * (-wn * sign(c)))
    # back through q / |q|: (I - qn qn^T) / |q|
    g_q = (g_unit - qn * wp.dot(qn, g_unit)) / q_len
    grad_rotations[i] = grad_rotations[i] + g_q
    wp.atomic_add(loss_stripes, row, LOSS_NORMAL, wn * (1.0 - wp.abs(c)))
    # eq. 7: push opacities towards 0 or 1; d/dl [log s + log(1 - s)] = 1 - 2 s
    s = 1.0 / (1.0 + wp.exp(-opacity_logits[i]))
    ws = lambda_sparse * inv_active
    grad_opacity_logits[i] = grad_opacity_logits[i] + ws * (1.0 - 2.0 * s)
    wp.atomic_add(loss_stripes, row, LOSS_SPARSE, ws * (wp.log(wp.max(s, 1e-12)) + wp.log(wp.max(1.0 - s, 1e-12))))


@wp.kernel(enable_backward=False)
def sum_loss_stripes(loss_stripes: wp.array2d(dtype=float), loss: wp.array(dtype=float)):
    """One thread per loss slot: adds the slot's partial sums into loss and zeroes them for the next pass."""
    slot = wp.tid()
    total = float(0.0)
    for row in range(loss_stripes.shape[0]):
        total += loss_stripes[row, slot]
        loss_stripes[row, slot] = 0.0
    loss[slot] = loss[slot] + total
