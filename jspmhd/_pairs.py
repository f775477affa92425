"""Pair geometry on a dense (N, K) neighbour list padded with index N, and the blocked
evaluation of pair sums.

Layout: pair scalars are (N, K); pair vectors are stored component-first, (C, N, K), and
per-particle vectors broadcast as (C, N, 1). Component-first keeps every sum over components
an elementwise add and every neighbour sum a reduction over the contiguous last axis, which
XLA:CPU vectorises (a trailing axis of length 2 or 3 does not).

Pair sums run block by block over the rows (`map_rows`: a ``lax.map`` over blocks of about
2^15 pair slots in float64, 2^16 in float32, then the tail rows of the crowded particles), so
that the temporaries stay bounded; the formulas see (B, K) blocks with the same layout as
above.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._state import Box

__all__ = ["Pairs", "pair_geometry", "gather", "gather_vector", "as_columns", "pad3",
           "safe_sqrt", "dot", "materialise", "block_pairs", "block_count", "map_blocks",
           "map_rows"]


class Pairs(eqx.Module):
    """Separations of every listed pair.

    Attributes:
        idx: neighbour indices (N, K), padded with N.
        mask: True for real pairs, (N, K).
        dx: minimum-image r_a - r_b, (ndim, N, K); zero for padding.
        r: |r_ab|, (N, K); zero for padding.
        rhat: r_ab / |r_ab|, (ndim, N, K); zero where r = 0 (gradient-safe).
    """

    idx: Array
    mask: Array
    dx: Array
    r: Array
    rhat: Array


def gather(values: Array, idx: Array) -> Array:
    """values[idx] along axis 0 with padding indices clipped (callers mask them)."""
    return jnp.take(values, idx, axis=0, mode="clip")


def gather_vector(values: Array, idx: Array) -> Array:
    """Rows of values (N, C) at idx (N, K), component-first: (C, N, K)."""
    return jnp.stack([gather(values[:, c], idx) for c in range(values.shape[1])])


def as_columns(values: Array) -> Array:
    """Per-particle vectors (N, C) as (C, N, 1), to broadcast against (C, N, K)."""
    return values.T[:, :, None]


def safe_sqrt(x: Array) -> Array:
    """sqrt(max(x, 0)) with a zero (not infinite) derivative at x <= 0."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def dot(a: Array, b: Array, ncomp: int | None = None) -> Array:
    """sum_c a[c] b[c] over the first ``ncomp`` components (leading axis).

    One product of the stacked components and a sum over them, not a sum of per-component
    products: reverse-mode AD then transposes one slice per operand instead of one per
    component (each a zero-padded (3, B, K) buffer of its own in the backward pass). A
    gradient through a 64^2 run took 46 instead of 59 ms per step; the forward pair passes
    are as fast (Orszag-Tang 128^2 step: 40.0 against 45.3 ms, min 35.4 / 35.1)."""
    n = min(a.shape[0], b.shape[0]) if ncomp is None else ncomp
    return jnp.sum(a[:n] * b[:n], axis=0)


def pad3(vec: Array) -> Array:
    """Pad a component-first ndim-vector (ndim, ...) to 3 components with zeros."""
    ndim = vec.shape[0]
    if ndim == 3:
        return vec
    return jnp.concatenate([vec, jnp.zeros((3 - ndim,) + vec.shape[1:], vec.dtype)], axis=0)


def pair_geometry(x: Array, idx: Array, box: Box) -> Pairs:
    """Args: x positions (N, ndim); idx (N, K) neighbour indices padded with N; box.

    Returns: `Pairs` (every particle's row: `block_pairs` with the block = all particles).
    """
    return block_pairs(x, x, idx, box)


def materialise(tree, always_true):
    """Identity that makes XLA compute ``tree`` once, into buffers.

    Without it XLA:CPU fuses a producer into each of its consumers, recomputing it for every
    one (e.g. the kernel gradients and signal speeds of a pair for each of the dozen pair
    sums that use them, or the per-cell tables of the neighbour search for each particle).
    An optimisation barrier does not help (XLA:CPU expands it before fusion), a conditional
    does: fusion never crosses its boundary. ``always_true`` must be a traced boolean that is
    True at run time. (Under vmap with a batched predicate the cond becomes a select and the
    values may be fused again: still correct, only slower.)
    """
    def same(t):  # a second, formally different identity (JAX drops a cond whose branches
        return jax.tree.map(lambda a: a + jnp.zeros((), a.dtype), t)  # are one jaxpr)

    return jax.lax.cond(always_true, lambda t: t, same, tree)


def block_pairs(x_a: Array, x: Array, idx: Array, box: Box) -> Pairs:
    """`Pairs` of a block of rows: x_a (B, ndim) positions of the block's particles, x (N,
    ndim) all positions, idx (B, K) their neighbour indices padded with N."""
    n, ndim = x.shape
    mask = idx < n
    comps = []
    for axis in range(ndim):
        d = x_a[:, axis][:, None] - gather(x[:, axis], idx)
        if box.periodic[axis]:
            # (a product with 1/L, not a division per pair: the rounding can differ only
            # where d/L is within an ulp of a half-integer, half a box apart, never a pair
            # of neighbours, so the separations are bitwise those of d / L)
            L = box.size[axis]
            d = d - L * jnp.round(d * (1.0 / L))
        comps.append(jnp.where(mask, d, 0.0))
    dx = jnp.stack(comps)
    r = safe_sqrt(dot(dx, dx))
    inv_r = jnp.where(r > 0, 1.0 / jnp.where(r > 0, r, 1.0), 0.0)
    return Pairs(idx=idx, mask=mask, dx=dx, r=r, rhat=dx * inv_r[None])


def block_count(n: int, k: int, block_size: int | None = None, itemsize: int = 8) -> int:
    """Number of row blocks for N particles with K slots: blocks of ``block_size`` rows, or by
    default of about `_DEFAULT_BLOCK_SLOTS` pair slots for ``itemsize``-byte floats
    (`map_blocks` keeps the rows per block off multiples of 64)."""
    if block_size is None:
        slots = _DEFAULT_BLOCK_SLOTS.get(int(itemsize), _DEFAULT_BLOCK_SLOTS[8])
        block_size = max(64, slots // max(k, 1))
    return max(1, -(-n // int(block_size)))


# pair slots per block: 2^15 in float64, 2^16 in float32 (256 KiB per float array). Each
# block costs a few dozen kernel launches whatever its size, and small blocks spent much of
# the step on them; from about 2^15 slots XLA also splits a block's larger fused loops over
# two threads. 40 fixed steps, interleaved, 2^13 -> 2^15 slots in float64: Orszag-Tang 128^2
# (K = 24) 42-44 -> 36-37 ms per step (on one core 57 -> 60 ms: the gain is the second
# core), the blast wave's late state (K = 28) 65.6 -> 56.2 ms; 2^16 and 2^17 were slower
# again (37.7, 51.0 ms: the blocks leave the cache). float32, 2^13 -> 2^16: 32-34 -> 27 ms,
# 42.6 -> 35.5 ms. Optimised, the block size changes the results only in the last bits.
_DEFAULT_BLOCK_SLOTS = {8: 2**15, 4: 2**16}


def _blocks_of(rows: int, n_blocks: int) -> tuple[int, int]:
    """(blocks, rows per block) for about ``n_blocks`` blocks of ``rows`` rows, with the rows
    per block not a multiple of 64.

    A block's per-row temporaries (B,), (B, 3), (B, K) are laid out one after the other; with
    B a multiple of 128 their f64 sizes are multiples of 1 KiB, so the fused pair sums, which
    stream a few dozen of them at the same row, find them all in a few cache sets. Orszag-Tang
    128^2 (K = 24) took 68 ms per RHS with 256 rows per block against 44 ms with 257 and
    38-40 ms with 329 (the default of 2^13 slots then), also on one core; K = 32 then had 256
    rows by default (70 ms; 264 rows: 47 ms), K = 64 128 rows (176 ms; 129 rows: 128 ms)."""
    size = -(-rows // max(int(n_blocks), 1))
    if size % 64 == 0:
        size += 1
    return max(1, -(-rows // size)), size


def map_blocks(fn, x_rows: Array, x: Array, idx: Array, box: Box, own, n_blocks: int):
    """Evaluate a pair sum block by block over rows of neighbour indices.

    ``fn(pairs, own_block) -> pytree of (B, ...) arrays`` computes the sums of B rows from
    their `Pairs` (B, K) and the block's slice of ``own`` (a pytree of (R, ...) arrays, one
    entry per row: the row's own particle's values; neighbour values are gathered inside
    ``fn`` from arrays it closes over, with ``pairs.idx``). x_rows (R, ndim) are the rows'
    own positions, x (N, ndim) all positions, idx (R, K) the rows' neighbours padded with N.
    With ``n_blocks > 1`` the rows are padded to ``n_blocks * B`` (padding rows have no
    neighbours) and processed in a ``lax.map``, so that the (B, K) temporaries of one block
    stay in cache; the result is the same as one block of R rows.

    Returns: the pytree of ``fn``'s outputs with leading axis R.
    """
    n = x.shape[0]
    rows, k = idx.shape
    if n_blocks <= 1:
        return fn(block_pairs(x_rows, x, idx, box), own)
    n_blocks, size = _blocks_of(rows, n_blocks)
    pad = n_blocks * size - rows

    def split(a, fill):
        a = jnp.concatenate([a, jnp.broadcast_to(fill, (pad,) + a.shape[1:]).astype(a.dtype)])
        return a.reshape((n_blocks, size) + a.shape[1:])

    # padding rows: a copy of the first row's particle with no neighbours (no pairs)
    blocks = (split(x_rows, x_rows[0]), split(idx, jnp.full((k,), n, idx.dtype)),
              jax.tree.map(lambda a: split(a, a[0]), own))

    def body(block):
        xb, ib, ob = block
        return fn(block_pairs(xb, x, ib, box), ob)

    # rematerialised under reverse-mode AD: the backward pass recomputes a block's pair
    # intermediates from its inputs instead of storing every (B, K) intermediate of every
    # block (hundreds of them, copied into stacked residuals): a gradient through a 64^2 run
    # took 59 instead of 89 ms per step and 112 instead of 299 MiB of XLA temporaries
    # (`benchmarks/bench_tune.py --steps 100`); the forward program is unchanged (bitwise)
    out = jax.lax.map(jax.checkpoint(body, prevent_cse=False), blocks)
    return jax.tree.map(lambda a: a.reshape((n_blocks * size,) + a.shape[2:])[:rows], out)


def map_rows(fn, x: Array, nlist, box: Box, own, n_blocks: int, combine=None):
    """`map_blocks` over the rows of a `jspmhd.neighbours.NeighbourList`, tail rows included.

    The tail rows (the further neighbours of the few particles with more than K) are cut
    into rows of K and appended to the main rows, so that one compiled loop body serves all
    rows; their results are folded into their particles' rows with ``combine(a, b)``
    (default: addition; a zero row is the identity for particles without a tail, so
    ``combine`` may also take the maximum of non-negative values).

    Args: fn as in `map_blocks`; x (N, ndim); nlist; box; own: pytree of (N, ...) arrays;
        n_blocks: the number of blocks for the N main rows (more for the tail).

    Returns: the pytree of ``fn``'s outputs with leading axis N.
    """
    combine = combine or (lambda a, b: jax.tree.map(jnp.add, a, b))
    ids = nlist.tail_ids
    n, k = nlist.idx.shape
    if ids.shape[0] == 0:
        return map_blocks(fn, x, x, nlist.idx, box, own, n_blocks)
    m, k_tail = nlist.tail_idx.shape
    parts = -(-k_tail // k)  # a tail row becomes `parts` rows of K
    tail = jnp.concatenate([nlist.tail_idx, jnp.full((m, parts * k - k_tail), n, jnp.int32)],
                           axis=1).reshape(m * parts, k)
    owners = jnp.repeat(jnp.minimum(ids, n - 1), parts)
    rows = n + m * parts
    out = map_blocks(fn, jnp.concatenate([x, x[owners]]), x,
                     jnp.concatenate([nlist.idx, tail]), box,
                     jax.tree.map(lambda a: jnp.concatenate([a, a[owners]]), own),
                     max(1, -(-n_blocks * rows // n)) if n_blocks > 1 else 1)
    main = jax.tree.map(lambda a: a[:n], out)
    pieces = jax.tree.map(lambda a: a[n:].reshape((m, parts) + a.shape[1:]), out)
    folded = jax.tree.map(lambda a: a[:, 0], pieces)
    for j in range(1, parts):
        folded = combine(folded, jax.tree.map(lambda a, j=j: a[:, j], pieces))
    slot = nlist.tail_slot()
    folded = jax.tree.map(
        lambda t: jnp.concatenate([t, jnp.zeros((1,) + t.shape[1:], t.dtype)])[slot], folded)
    return combine(main, folded)
