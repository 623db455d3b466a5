"""A matrix product over the last axis whose backward is arranged for XLA:CPU (the same math: the two dots
of its gradients, to float rounding).

`channel_dot(x, w)` = x [..., K] @ w [K, F]. The weight's gradient contracts over every leading axis
(pixels, tokens), and XLA:CPU's dot reads its left operand contracting over its minor axis, so one
operand of that dot is copied transposed. Computed as (g^T x)^T when x is the wider operand (K > F),
the copy is of the narrower one (and the small [F, K] result is transposed instead). Measured on the
ResNet's convolutions as dots (models/resnet.py DotConv): OFA-tiny's step 9.62 -> 8.09 s
(benchmarks/bench_train.py, arms in one process, BENCHMARKS.md).

`barrier=True` materialises the incoming gradient once (an optimization barrier): without it XLA:CPU fuses
the gradient's producer (a BatchNorm's backward, a ReLU mask) twice, into the input-gradient dot's
operand and into the transposed copy the weight-gradient dot reads (a ResNet-50 stage-1 bottleneck's
forward + backward 342 against 195 ms at batch 32; OFA-tiny's step 9266 -> 8915 ms).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def channel_dot(x: jnp.ndarray, w: jnp.ndarray, barrier: bool = False, out_dtype=None) -> jnp.ndarray:
    """x [..., K] @ w [K, F] -> [..., F] (in `out_dtype`, default x's), as jnp.einsum computes it."""
    return jnp.einsum("...k,kf->...f", x, w, preferred_element_type=out_dtype)


def _fwd(x, w, barrier, out_dtype):
    return channel_dot(x, w, barrier, out_dtype), (x, w)


def _bwd(barrier, out_dtype, res, g):
    x, w = res
    if barrier:
        g = jax.lax.optimization_barrier(g)
    k, f = w.shape
    x2, g2 = x.reshape(-1, k), g.reshape(-1, f)
    dx = jnp.einsum("nf,kf->nk", g2, w.astype(g.dtype)).astype(x.dtype).reshape(x.shape)
    if k > f:  # copy the narrower operand transposed (see the module's docstring)
        dw = jnp.einsum("nf,nk->fk", g2, x2.astype(g.dtype)).T
    else:
        dw = jnp.einsum("nk,nf->kf", x2.astype(g.dtype), g2)
    return dx, dw.astype(w.dtype)


channel_dot.defvjp(_fwd, _bwd)
