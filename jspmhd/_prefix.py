"""Integer prefix sums and stream compaction that compile into a few small kernels.

``jnp.cumsum`` lowers to a reduce-window. XLA:CPU compiles every reduce-window as an LLVM
module of its own (5-30 ms each) and rewrites a long one into a tree of several;
``jnp.nonzero(..., size=k)`` is a cumsum and more. The neighbour build had about twenty of
them per grid, a fifth of its compile time. Here a prefix sum along an axis of at
most `BLOCK` entries is a product with an upper-triangular matrix of ones (exact in integers:
the same numbers, bitwise), and a longer axis is cut into blocks of `BLOCK`, whose totals are
summed the same way.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["BLOCK", "cumsum", "first_true"]

# the longest axis summed by one triangular product
BLOCK = 32


def _triangular_sum(x):
    """Inclusive prefix sums along the last axis (length <= BLOCK) of integer x."""
    length = x.shape[-1]
    upper = np.triu(np.ones((length, length), dtype=x.dtype))  # upper[i, j] = i <= j
    return jax.lax.dot_general(x, jnp.asarray(upper), (((x.ndim - 1,), (0,)), ((), ())),
                               preferred_element_type=x.dtype)


def cumsum(x, axis: int = -1):
    """Inclusive prefix sums of an integer array along ``axis`` (``jnp.cumsum``'s values).

    Args:
        x: integer array of any shape (the sums must fit its dtype, as for ``jnp.cumsum``).
        axis: the axis summed along.

    Returns: array of x's shape and dtype.
    """
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.integer):
        raise TypeError(f"cumsum: x must be an integer array, got {x.dtype}")
    if x.ndim == 0:
        raise ValueError("cumsum: x must have at least one axis")
    x = jnp.moveaxis(x, axis, -1)
    length = x.shape[-1]
    if length <= BLOCK:
        out = _triangular_sum(x) if length > 0 else x
    else:
        n_blocks = -(-length // BLOCK)
        padded = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, n_blocks * BLOCK - length)])
        within = _triangular_sum(padded.reshape(x.shape[:-1] + (n_blocks, BLOCK)))
        totals = within[..., -1]
        before = cumsum(totals) - totals  # the sum of the blocks before each block
        out = (within + before[..., None]).reshape(x.shape[:-1] + (n_blocks * BLOCK,))
        out = out[..., :length]
    return jnp.moveaxis(out, -1, axis)


def first_true(mask, size: int, fill_value: int):
    """Indices of the first ``size`` True entries of a 1D mask, ascending, padded with
    ``fill_value`` (``jnp.nonzero(mask, size=size, fill_value=fill_value)[0]`` as int32),
    and the number of True entries (which may exceed ``size``).

    Args:
        mask: (N,) bool.
        size: the number of indices returned (static).
        fill_value: the index of the padding.

    Returns: ((size,) int32 indices, int32 scalar count).
    """
    mask = jnp.asarray(mask, bool)
    if mask.ndim != 1:
        raise ValueError(f"first_true: mask must be 1D, got shape {mask.shape}")
    n = mask.shape[0]
    if n == 0:
        return jnp.full((size,), fill_value, jnp.int32), jnp.zeros((), jnp.int32)
    running = cumsum(mask.astype(jnp.int32))
    rank = running - 1  # of each True entry among the True ones
    out = jnp.full((size,), fill_value, jnp.int32)
    out = out.at[jnp.where(mask, rank, size)].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return out, running[-1]
