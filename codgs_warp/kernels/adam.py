"""Adam (Kingma and Ba) on a flat float32 parameter array, one thread per element; the NumPy twin is
``tests/reference_fit.py``.

``m = b1 m + (1 - b1) g``, ``v = b2 v + (1 - b2) g^2``, ``p -= lr (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)``;
the bias corrections are passed in (``c1 = 1 - b1^t``, ``c2 = 1 - b2^t``) so that one launch serves any step.
Two rates in one launch: element ``i`` uses ``lr_head`` where ``i % row`` < ``head`` and ``lr_tail`` otherwise (the SH
coefficients ``[N, K, 3]``: row = 3K, head = 3, the degree-0 term at its own rate; row = head = 1 for one rate).
"""

import warp as wp


@wp.kernel(enable_backward=False)
def adam_step(
    params: wp.array(dtype=wp.float32),  # [E] in/out
    grads: wp.array(dtype=wp.float32),  # [E]
    m: wp.array(dtype=wp.float32),  # [E] in/out first moment
    v: wp.array(dtype=wp.float32),  # [E] in/out second moment
    lr_head: float,
    lr_tail: float,
    row: int,
    head: int,
    beta1: float,
    beta2: float,
    eps: float,
    c1: float,
    c2: float,
):
    i = wp.tid()
    lr = lr_head
    if i % row >= head:
        lr = lr_tail
    g = grads[i]
    mi = beta1 * m[i] + (1.0 - beta1) * g
    vi = beta2 * v[i] + (1.0 - beta2) * g * g
    m[i] = mi
    v[i] = vi
    params[i] = params[i] - lr * (mi / c1) / (wp.sqrt(vi / c2) + eps)
