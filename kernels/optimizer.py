"""Fused Adam step over a flat float view of one surfel parameter (`width` floats per surfel).

Each surfel keeps its own step count, so surfels added late get Adam's bias correction from their first
step rather than the map's. Frozen surfels are skipped: their parameters and moments stay as they are.
"""

import warp as wp

__all__ = ["adam_step", "count_steps"]


@wp.kernel(enable_backward=False)
def adam_step(
    count: int,
    width: int,
    params: wp.array(dtype=float),
    grads: wp.array(dtype=float),
    m: wp.array(dtype=float),
    v: wp.array(dtype=float),
    steps: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.int32),
    frozen_bit: int,
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
    lower: float,
    upper: float,
    skip_unseen: int,
):
    """params -= lr * m_hat / (sqrt(v_hat) + eps), kept within [lower, upper]; the gradient is consumed.
    One thread per surfel walks its `width` floats: the bias correction is computed once per surfel.
    skip_unseen: a surfel whose gradient is zero in all `width` floats keeps its value and moments (a step
    over a sample of the image, where most surfels are not seen: their moments would otherwise carry them on,
    a sample's rare gradients giving steps many times the learning rate)."""
    i = wp.tid()
    if i >= count or (flags[i] & frozen_bit) != 0:
        return
    if skip_unseen != 0:
        seen = int(0)
        for c in range(width):
            if grads[i * width + c] != 0.0:
                seen = 1
        if seen == 0:
            return
    t = float(steps[i] + 1)
    m_correction = 1.0 - wp.pow(beta1, t)
    v_correction = 1.0 - wp.pow(beta2, t)
    for c in range(width):
        j = i * width + c
        g = grads[j]
        grads[j] = 0.0
        mj = beta1 * m[j] + (1.0 - beta1) * g
        vj = beta2 * v[j] + (1.0 - beta2) * g * g
        m[j] = mj
        v[j] = vj
        m_hat = mj / m_correction
        v_hat = vj / v_correction
        params[j] = wp.clamp(params[j] - lr * m_hat / (wp.sqrt(v_hat) + eps), lower, upper)


@wp.kernel(enable_backward=False)
def count_steps(count: int, steps: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32), frozen_bit: int):
    """Advance the per-surfel step counts after every parameter took its step."""
    i = wp.tid()
    if i < count and (flags[i] & frozen_bit) == 0:
        steps[i] = steps[i] + 1
