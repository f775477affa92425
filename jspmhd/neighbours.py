"""Cell-list neighbour lists with fixed capacities and an overflow flag (jax-md style).

The list is dense: ``idx`` has shape (N, K) (int32); row ``a`` holds the neighbours ``b`` of
particle ``a`` (never ``a`` itself), in no particular order, padded at the end of the row
with the value ``N`` (one past the last particle, so ``idx < N`` is the validity mask and a
gather from an array padded with one extra row is safe).

Pair criterion (symmetric: ``b`` is in row ``a`` iff ``a`` is in row ``b``)::

    |r_ab| < support * max(h_a, h_b) * (1 + skin)

evaluated as ``|r_ab|^2 < max(R_a^2, R_b^2)`` with ``R = support * (1 + skin) * h``, where
``r_ab`` is the minimum-image separation on periodic axes. ``support`` is the kernel support
radius in units of ``h`` (2 for the cubic spline, 3 for the quintic) and ``skin`` a relative
margin, so that ``h`` may grow by the factor ``1 + skin`` (e.g. during a density solve)
without a rebuild.
There are no extra pairs beyond that radius: when ``overflow`` is False the list equals
`brute_force` exactly.

Algorithm of `build` (pure, jit-able, vmappable, all shapes fixed by the
`NeighbourCapacity`, no host syncs, no Python loops over particles):

1. bin the positions (wrapped on periodic axes, clamped into the grid on open axes) into a
   fixed grid of cells no narrower than the largest search radius and sort the particles by
   cell (one integer-key sort);
2. for every cell, list the contents of its 3^ndim stencil cells (``stencil_capacity``
   slots, padded) and gather their coordinates and radii into small per-cell tables;
3. test every particle against its cell's candidate list (a dense (N, slots) computation,
   in sorted order) and pack the hits into 64-bit words;
4. compact each particle's hit words into its ``K`` slots without sorting: the prefix sum of
   the words' popcounts gives, for every slot, the word that holds it, and a branch-free
   binary search with popcounts gives the bit, i.e. the candidate.

Capacities (`NeighbourCapacity`) are sized on the host by `allocate` and grown by
`reallocate` after an overflow. ``overflow`` is True when the list is not to be trusted:

* a cell held more than ``cell_capacity`` particles,
* a cell's 3^ndim stencil held more than ``stencil_capacity`` particles (candidates),
* a particle had more than ``max_neighbours`` neighbours (its row then holds only some of
  them; ``count`` still reports the true number),
* the current search radius ``support * (1 + skin) * max(h)`` is not smaller than the cell
  width fixed at allocation (h grew too much), or
* a periodic axis is shorter than twice the search radius: the minimum image is then
  ambiguous (a pair may interact through two images), so callers should raise "box smaller
  than the kernel support"; `allocate` and `reallocate` cannot cure this one.

When ``overflow`` is False the list is exact. The separations are evaluated from the
positions wrapped into the box (``lower + (x - lower) mod L``), so for positions given
outside a periodic box they may differ from ``Box.displacement`` of the raw positions in the
last bit; only pairs within rounding of the search radius (which includes the skin, so the
kernel vanishes there) can be affected.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._pairs import materialise
from ._state import Box

__all__ = [
    "NeighbourCapacity",
    "NeighbourList",
    "allocate",
    "brute_force",
    "size",
    "build",
    "reallocate",
    "update",
]

# Relative tolerance on the cell-width and box-length checks: a search radius within this
# factor of the cell width is treated as too large, so that rounding in the binning can never
# separate two neighbours by more than one cell.
_WIDTH_TOL = 1e-9
_WORD_BITS = 64


def _word_bits() -> int:
    """Bits per packed hit word: 64, or 32 where JAX runs without 64-bit types (x64 off, as
    in ``jspmhd run --dtype float32``; uint64 would silently become uint32 and lose hits)."""
    return _WORD_BITS if jax.config.jax_enable_x64 else 32


def _word_dtype():
    return jnp.uint64 if _word_bits() == 64 else jnp.uint32
# stencil tables up to this many entries are embedded as constants (faster to compile),
# larger ones computed in the graph
_MAX_CONSTANT = 2**18
# the distance test of the build runs in blocks of rows above this many (particle, candidate)
# entries, so that its temporaries stay bounded (crowded cells in 3D: tens of GB otherwise)
_MAX_TEST_ENTRIES = 2**24
# up to this many hit words per particle, slots find their word by unrolled selects
_UNROLL_WORDS = 12


class NeighbourCapacity(eqx.Module):
    """Fixed sizes of a neighbour list (all static and hashable; safe in a static field).

    Attributes:
        max_neighbours: K, the number of slots per row of ``idx``.
        cell_capacity: the most particles one cell may hold.
        cells_per_axis: the fixed cell grid over the box, one int per axis. On a periodic
            axis where fewer than 3 cells of the required width fit it is 1 (one cell, so
            that no candidate is counted twice); on an open axis any count >= 1 is fine.
        support: the kernel support radius in units of h.
        skin: the relative margin on the search radius.
        stencil_capacity: the most particles the 3^ndim stencil cells around one cell may
            hold together: the number of candidates tested per particle. None (default)
            means (number of stencil cells) * cell_capacity, which can never overflow
            before ``cell_capacity`` does.
        tail_rows: the most particles that may have more than ``max_neighbours``
            neighbours (0, the default: none may). Their neighbours beyond the first
            ``max_neighbours`` go into ``tail_rows`` extra rows of ``tail_neighbours`` slots,
            so that ``max_neighbours`` can follow the typical count (a high percentile) and a
            few crowded particles do not make every row wide.
        tail_neighbours: the slots of each tail row.
    """

    max_neighbours: int = eqx.field(static=True)
    cell_capacity: int = eqx.field(static=True)
    cells_per_axis: tuple[int, ...] = eqx.field(static=True)
    support: float = eqx.field(static=True)
    skin: float = eqx.field(static=True)
    stencil_capacity: int | None = eqx.field(static=True)
    tail_rows: int = eqx.field(static=True)
    tail_neighbours: int = eqx.field(static=True)

    def __init__(self, max_neighbours, cell_capacity, cells_per_axis, support, skin=0.1,
                 stencil_capacity=None, tail_rows=0, tail_neighbours=0):
        self.max_neighbours = int(max_neighbours)
        self.cell_capacity = int(cell_capacity)
        self.cells_per_axis = tuple(int(c) for c in cells_per_axis)
        self.support = float(support)
        self.skin = float(skin)
        self.stencil_capacity = None if stencil_capacity is None else int(stencil_capacity)
        self.tail_rows = int(tail_rows)
        self.tail_neighbours = int(tail_neighbours) if self.tail_rows > 0 else 0
        if self.tail_rows < 0 or self.tail_neighbours < 0 or (
                self.tail_rows > 0 and self.tail_neighbours < 1):
            raise ValueError(
                f"NeighbourCapacity: tail_rows must be >= 0 and tail_neighbours >= 1 where "
                f"tail_rows > 0, got {self.tail_rows} and {self.tail_neighbours}"
            )
        if self.max_neighbours < 1 or self.cell_capacity < 1:
            raise ValueError(
                f"NeighbourCapacity: max_neighbours and cell_capacity must be >= 1, got "
                f"{self.max_neighbours} and {self.cell_capacity}"
            )
        if self.stencil_capacity is not None and self.stencil_capacity < 1:
            raise ValueError(
                f"NeighbourCapacity: stencil_capacity must be >= 1, got {self.stencil_capacity}"
            )
        if not self.cells_per_axis or min(self.cells_per_axis) < 1:
            raise ValueError(f"NeighbourCapacity: bad cells_per_axis {self.cells_per_axis}")

    def replace(self, **changes) -> NeighbourCapacity:
        """A copy with some fields changed, e.g. ``cap.replace(max_neighbours=64)``."""
        return dataclasses.replace(self, **changes)

    @property
    def total_neighbours(self) -> int:
        """The most neighbours one particle may have: max_neighbours (+ tail_neighbours)."""
        return self.max_neighbours + self.tail_neighbours

    @property
    def radius_factor(self) -> float:
        """support * (1 + skin): the search radius in units of h."""
        return self.support * (1.0 + self.skin)

    @property
    def stencil_cells(self) -> int:
        """Number of cells in the stencil: 3 per axis with more than one cell, else 1."""
        return 3 ** sum(c > 1 for c in self.cells_per_axis)

    def capped(self, n: int) -> NeighbourCapacity:
        """This capacity with no buffer larger than ``n`` particles need: at most n - 1
        neighbours, n per cell, n candidates (headroom factors on counts near n would otherwise
        grow the buffers without bound)."""
        limits = {"max_neighbours": max(n - 1, 1), "cell_capacity": n, "tail_rows": n,
                  "tail_neighbours": max(n - 1 - self.max_neighbours, 1)}
        if self.stencil_capacity is not None:
            limits["stencil_capacity"] = n
        return self.replace(**{k: min(getattr(self, k), v) for k, v in limits.items()})

    def candidates(self) -> int:
        """Candidate slots per particle: ``stencil_capacity``, capped at (stencil cells) *
        ``cell_capacity``."""
        full = self.stencil_cells * self.cell_capacity
        return full if self.stencil_capacity is None else min(self.stencil_capacity, full)


class NeighbourList(eqx.Module):
    """A dense neighbour list and its diagnostics.

    Attributes:
        idx: (N, K) int32; row a lists the neighbours of a, padded at the end with N.
        count: (N,) int32, the number of neighbours found per particle (may exceed K when
            ``overflow``; the row then holds only the first K).
        overflow: scalar bool; True if the list is not to be trusted (see the module doc).
        max_count: int32 scalar, the largest number of neighbours found in a row.
        max_occupancy: int32 scalar, the largest number of particles in one cell.
        max_candidates: int32 scalar, the largest number of particles in one cell's stencil.
        max_radius: float scalar, the largest search radius support * (1 + skin) * max(h).
        capacity: the `NeighbourCapacity` (static).
        tail_ids: (tail_rows,) int32, the particles with more than K neighbours (padded
            with N): tail row j continues row ``tail_ids[j]`` of ``idx``.
        tail_idx: (tail_rows, tail_neighbours) int32, their further neighbours, padded with
            N.
        max_tail_rows: int32 scalar, the number of particles with more than K neighbours.
    """

    idx: Array
    count: Array
    overflow: Array
    max_count: Array
    max_occupancy: Array
    max_candidates: Array
    max_radius: Array
    capacity: NeighbourCapacity = eqx.field(static=True)
    tail_ids: Array
    tail_idx: Array
    max_tail_rows: Array

    @property
    def mask(self) -> Array:
        """(N, K) bool, True on the valid entries of ``idx``."""
        return self.idx < self.idx.shape[0]

    def tail_slot(self) -> Array:
        """(N,) int32: the tail row of each particle, ``tail_rows`` for those without one."""
        n, m = self.idx.shape[0], self.tail_ids.shape[0]
        slots = jnp.full((n + 1,), m, jnp.int32)
        return slots.at[self.tail_ids].set(jnp.arange(m, dtype=jnp.int32))[:n]

    def dense(self) -> Array:
        """Every neighbour in one (N, max_neighbours + tail_neighbours) array padded with N:
        ``idx`` with each particle's tail row appended (the layout of the density solve
        and of the Lagrangian)."""
        n, m = self.idx.shape[0], self.tail_ids.shape[0]
        if m == 0:
            return self.idx
        rows = jnp.concatenate([self.tail_idx,
                                jnp.full((1, self.tail_idx.shape[1]), n, jnp.int32)])
        return jnp.concatenate([self.idx, rows[self.tail_slot()]], axis=1)


# --------------------------------------------------------------------------------------
# static layout helpers (numpy, evaluated at trace time)


def _stencil(cells_per_axis, periodic, xp=np):
    """(M + 1, S) int32 table of the stencil cells of every cell, with ``xp`` numpy (host)
    or jax.numpy (computed in the graph from an iota, so that no large constant is embedded
    in the program). Index M is an empty cell: used where the stencil leaves an open axis,
    and row M is all M. Column S // 2 is the cell itself."""
    nc = tuple(cells_per_axis)
    m = int(np.prod(nc))
    strides = np.cumprod((1,) + nc[::-1])[:-1][::-1]
    flat = xp.arange(m + 1, dtype=np.int32)
    coords = [(flat // int(strides[d])) % nc[d] for d in range(len(nc))]
    offsets = [(0,) if n == 1 else (-1, 0, 1) for n in nc]
    columns = []
    for off in itertools.product(*offsets):
        index = xp.zeros(m + 1, dtype=np.int32)
        valid = flat < m
        for d, n in enumerate(nc):
            c = coords[d] + off[d]
            if periodic[d]:
                c = c % n
            else:
                valid = valid & (c >= 0) & (c < n)
            index = index + c * int(strides[d])
        columns.append(xp.where(valid, index, m).astype(np.int32))
    return xp.stack(columns, axis=-1)


def _layout(capacity: NeighbourCapacity):
    """Static layout of a particle's candidate list and of its packed hit words.

    The ``T`` candidate slots (the contents of the stencil cells, concatenated in stencil
    order) are spread evenly over ``n_words = ceil(T / 64)`` 64-bit words (32-bit words with
    x64 off) of ``bits`` bits,
    each made of one or two chunks of ``chunk <= 32`` bits (so that no reduction is longer
    than 32, which XLA:CPU would rewrite into a slow reduce-window); bit ``b`` of word ``w``
    is candidate ``w * bits + b``.

    Returns:
        dict with n_slots (= n_words * bits >= T), chunk, n_words and bits.
    """
    t = capacity.candidates()
    n_words = math.ceil(t / _word_bits())
    per_word = math.ceil(math.ceil(t / n_words) / 32)  # chunks per word: 1 or 2
    chunk = math.ceil(t / (n_words * per_word))
    return dict(n_slots=n_words * per_word * chunk, chunk=chunk, n_words=n_words,
                bits=per_word * chunk)


def _cell_widths(cells_per_axis, box: Box):
    return box.size / jnp.asarray(cells_per_axis, dtype=box.size.dtype)


def _bin(cells_per_axis, xw, box: Box):
    """Flat cell index (N,) int32 of wrapped positions xw (N, ndim); clamped into the grid."""
    nc = tuple(cells_per_axis)
    w = _cell_widths(nc, box)
    ci = jnp.nan_to_num(jnp.floor((xw - box.lower) / w))  # NaN (a broken state): cell 0
    ci = jnp.clip(ci, 0, jnp.asarray(nc, dtype=ci.dtype) - 1).astype(jnp.int32)
    strides = np.cumprod((1,) + nc[::-1])[:-1][::-1].astype(np.int32)
    return jnp.sum(ci * jnp.asarray(strides), axis=-1, dtype=jnp.int32)


def _select_bit(word, rank):
    """Position of the rank-th (0-based) set bit of the uint64 (or uint32) ``word``
    (branch-free binary search with popcounts; the lower 32 bits first, then 32-bit lanes)."""
    if word.dtype == jnp.uint32:
        w, pos = word, jnp.zeros(jnp.shape(word), jnp.int32)
    else:
        low32 = (word & jnp.uint64(0xFFFFFFFF)).astype(jnp.uint32)
        c = jax.lax.population_count(low32).astype(jnp.int32)
        go = rank >= c
        w = jnp.where(go, (word >> jnp.uint64(32)).astype(jnp.uint32), low32)
        rank = jnp.where(go, rank - c, rank)
        pos = jnp.where(go, 32, 0).astype(jnp.int32)
    for width in (16, 8, 4, 2, 1):
        c = jax.lax.population_count(w & jnp.uint32((1 << width) - 1)).astype(jnp.int32)
        go = rank >= c
        rank = jnp.where(go, rank - c, rank)
        w = jnp.where(go, w >> jnp.uint32(width), w)
        pos = jnp.where(go, pos + width, pos)
    return pos


def _append(a, value):
    """a with one more entry, ``value``, at the end."""
    return jnp.concatenate([a, jnp.full((1,), value, a.dtype)])


def _wrap(x, box: Box):
    """Positions (N, ndim) wrapped into the box on periodic axes (lower + (x - lower) mod L,
    with the mod as a floor, cheaper than ``jnp.mod``); [lower, upper] up to rounding."""
    if not any(box.periodic):
        return x
    rel = x - box.lower
    wrapped = box.lower + (rel - box.size * jnp.floor(rel / box.size))
    return jnp.where(jnp.asarray(box.periodic), wrapped, x)


def _min_image(d, length):
    """Minimum image of differences |d| <= length of wrapped coordinates."""
    half = 0.5 * length
    return jnp.where(d > half, d - length, jnp.where(d < -half, d + length, d))


def _overflow_geometry(capacity: NeighbourCapacity, box: Box, max_radius):
    """True if the search radius is too large for the cell grid or the periodic box."""
    w = _cell_widths(capacity.cells_per_axis, box)
    bad = jnp.zeros((), dtype=bool)
    r = max_radius * (1.0 + _WIDTH_TOL)
    for d, n in enumerate(capacity.cells_per_axis):
        if n > 1:
            bad = bad | (r >= w[d])
        if box.periodic[d]:
            bad = bad | (2.0 * r > box.size[d])
    return bad


def _in_row_blocks(fn, rows, fills, n_blocks: int):
    """``fn(*rows)`` for a pytree ``rows`` of arrays with a leading axis R: at once if
    ``n_blocks <= 1``, else in a ``lax.map`` over ``n_blocks`` blocks of rows (bounded
    temporaries), the rows padded to a whole number of blocks with ``fills`` (a matching
    pytree of scalars; padding rows must be harmless to ``fn``) and its (R, ...) output
    trimmed back to R rows."""
    r = jax.tree.leaves(rows)[0].shape[0]
    if n_blocks <= 1:
        return fn(*rows)
    size = -(-r // n_blocks)
    pad = n_blocks * size - r

    def split(a, fill):
        a = jnp.concatenate([a, jnp.full((pad,) + a.shape[1:], fill, a.dtype)])
        return a.reshape((n_blocks, size) + a.shape[1:])

    out = jax.lax.map(lambda b: fn(*b), jax.tree.map(split, rows, fills))
    return jax.tree.map(lambda a: a.reshape((n_blocks * size,) + a.shape[2:])[:r], out)


# --------------------------------------------------------------------------------------
# building


@jax.jit
def build(capacity: NeighbourCapacity, positions, smoothing_length, box: Box) -> NeighbourList:
    """Build the neighbour list with the fixed sizes of ``capacity`` (pure; jit-able).

    Wrapped in ``jax.jit`` (the capacity has no array leaves, so it is part of the cache
    key), so that calls outside jit are compiled once per capacity and shape instead of
    running op by op; inside a jitted caller it is simply inlined. vmappable.

    Args:
        capacity: the `NeighbourCapacity` (static), e.g. ``allocate(...).capacity``.
        positions: (N, ndim) positions; on periodic axes any value (they are wrapped), on
            open axes values outside the box are binned into its edge cells (correct, only
            slower if many).
        smoothing_length: (N,) smoothing lengths h.
        box: the `Box` (its ndim must match ``len(capacity.cells_per_axis)``).

    Returns:
        `NeighbourList` with ``idx`` (N, max_neighbours) int32 padded with N. When
        ``overflow`` is False the list is exactly `brute_force`'s (as sets per row).
    """
    # the list is piecewise constant in x and h: no derivatives flow through it
    x = jax.lax.stop_gradient(jnp.asarray(positions))
    h = jax.lax.stop_gradient(jnp.asarray(smoothing_length, dtype=x.dtype))
    n, ndim = x.shape
    if ndim != box.ndim or len(capacity.cells_per_axis) != ndim:
        raise ValueError(
            f"neighbours: positions have ndim {ndim}, the box {box.ndim} and the capacity "
            f"{len(capacity.cells_per_axis)}"
        )
    if any(p and c == 2 for p, c in zip(box.periodic, capacity.cells_per_axis)):
        raise ValueError(
            f"neighbours: cells_per_axis {capacity.cells_per_axis}: a periodic axis needs 1 "
            "or at least 3 cells (with 2 its stencil would hold the same cell twice)"
        )
    lay = _layout(capacity)
    n_slots, chunk, n_words, bits = lay["n_slots"], lay["chunk"], lay["n_words"], lay["bits"]
    m = int(np.prod(capacity.cells_per_axis))
    k_max = capacity.max_neighbours
    if (m + 1) * capacity.stencil_cells <= _MAX_CONSTANT:  # (M + 1, S) stencil table
        nbr = jnp.asarray(_stencil(capacity.cells_per_axis, box.periodic))
    else:
        nbr = _stencil(capacity.cells_per_axis, box.periodic, jnp)
    n_sten = capacity.stencil_cells
    t_max = capacity.candidates()

    # 1. cells: sort by cell (one integer-key sort), cell start and count
    xw = _wrap(x, box)
    cell = _bin(capacity.cells_per_axis, xw, box)
    iota = jnp.arange(n, dtype=jnp.int32)
    key_dtype = jnp.int32 if (m + 1) * n < 2**31 else jnp.int64
    key = jax.lax.sort(cell.astype(key_dtype) * n + iota, is_stable=False)
    order = (key % n).astype(jnp.int32)  # particle at each sorted position
    cell_s = (key // n).astype(jnp.int32)  # cell of each sorted position
    count = jnp.zeros(m + 1, jnp.int32).at[cell].add(1)
    start = jnp.cumsum(count) - count
    sorted_pos = jnp.zeros(n, jnp.int32).at[order].set(iota)  # sorted position of each particle

    # 2. every cell's candidate list: its stencil cells' contents, concatenated in stencil
    #    order, as sorted positions (M + 1, n_slots), and the candidates' coordinates and
    #    radii^2 (empty slots: inf and 0, never a hit)
    sten_count = count[nbr]  # (M + 1, S)
    sten_end = jnp.cumsum(sten_count, axis=1)
    sten_begin = sten_end - sten_count
    n_cand = sten_end[:, -1]
    tt = jnp.arange(n_slots, dtype=jnp.int32)[None, :]
    offset = start[nbr] - sten_begin  # candidate t in stencil cell s is at offset[s] + t
    first = jnp.broadcast_to(offset[:, :1], (m + 1, n_slots))
    for j in range(1, n_sten):
        first = jnp.where(tt >= sten_begin[:, j : j + 1], offset[:, j : j + 1], first)
    valid = tt < jnp.minimum(n_cand, t_max)[:, None]
    cand = jnp.where(valid, first + tt, n)  # N: the sentinel
    cand = materialise(cand, n_cand[0] >= 0)  # computed once, not in each table below
    # sorted coordinates (one array per axis), radii^2 and ids, with the sentinel entry N
    xs = [_append(xw[:, d][order], jnp.inf) for d in range(ndim)]
    rs = _append(((capacity.radius_factor * h) ** 2)[order], 0.0)
    ids = _append(order, n)
    cand_x = [xs[d][cand] for d in range(ndim)]
    cand_r, cand_id = rs[cand], ids[cand]
    cand_x, cand_r, cand_id, xs, rs = materialise(
        (cand_x, cand_r, cand_id, xs, rs), n_cand[0] >= 0
    )

    # 3. distances, particles in sorted order against their cell's candidates: (N, n_slots),
    #    packed into hit words (N, n_words); in blocks of rows where (N, n_slots) is large
    # the particle itself is candidate t_self of its own cell (the centre stencil cell)
    t_self = sten_begin[cell_s, n_sten // 2] + iota - start[cell_s]
    wd = _word_dtype()
    shifts = jnp.left_shift(wd(1), jnp.arange(chunk, dtype=wd))
    per_word = bits // chunk

    def hit_words(own_x, own_r, own_cell, own_t):
        """Hit words (R, n_words) of R sorted particles against their cells' candidates."""
        rows = own_cell.shape[0]
        r2 = 0.0
        for d in range(ndim):
            diff = own_x[d][:, None] - cand_x[d][own_cell]
            if box.periodic[d]:
                diff = _min_image(diff, box.size[d])
            r2 = r2 + diff * diff
        hit = (r2 < jnp.maximum(own_r[:, None], cand_r[own_cell])) & (tt != own_t[:, None])
        # pack into 64-bit words: chunks of <= 32 bits, then per_word chunks per word
        hit = hit.reshape(rows, n_slots // chunk, chunk)
        pieces = jnp.sum(jnp.where(hit, shifts, wd(0)), axis=-1, dtype=wd)
        pieces = pieces.reshape(rows, n_words, per_word)
        out = pieces[..., 0]
        for q in range(1, per_word):
            out = out | (pieces[..., q] << wd(q * chunk))
        return out

    own = ([xs[d][:n] for d in range(ndim)], rs[:n], cell_s, t_self)
    # padding rows: at infinity with radius 0 in the empty cell m (no hits)
    words = _in_row_blocks(hit_words, own, ([jnp.inf] * ndim, 0.0, m, -1),
                           -(-n * n_slots // _MAX_TEST_ENTRIES))

    # 4. per particle (original order): compaction of the hit bits into K slots, and of the
    #    rows with more than K neighbours into the tail rows
    words = words[sorted_pos]  # (N, n_words)
    pop = jax.lax.population_count(words).astype(jnp.int32)
    incl = jnp.cumsum(pop, axis=-1)
    total = incl[:, -1]

    def compact(rows_words, rows_pop, rows_incl, rows_cell, first, width):
        """Slots first .. first + width - 1 of the given rows: neighbour ids, padded with N."""
        r = rows_words.shape[0]
        kk = first + jnp.arange(width, dtype=jnp.int32)[None, :]
        if n_words <= _UNROLL_WORDS:
            wk = jnp.zeros((r, width), jnp.int32)
            word_k = jnp.broadcast_to(rows_words[:, :1], (r, width))
            before = jnp.zeros((r, width), jnp.int32)
            for w in range(1, n_words):
                go = kk >= rows_incl[:, w - 1 : w]
                wk = jnp.where(go, w, wk)
                word_k = jnp.where(go, rows_words[:, w : w + 1], word_k)
                before = jnp.where(go, rows_incl[:, w - 1 : w], before)
        else:
            # word holding slot k: the number of words whose inclusive prefix is <= k
            wk = jnp.sum(rows_incl[:, None, :-1] <= kk[:, :, None], axis=-1, dtype=jnp.int32)
            word_k = jnp.take_along_axis(rows_words, wk, axis=1)
            before = jnp.take_along_axis(rows_incl - rows_pop, wk, axis=1)
        bit = _select_bit(word_k, kk - before)
        flat = jnp.minimum(wk * bits + bit, n_slots - 1)
        ids = cand_id.reshape(-1)[rows_cell[:, None] * n_slots + flat]
        return jnp.where(kk < rows_incl[:, -1:], ids, n).astype(jnp.int32)

    def compact_rows(rows_words, rows_pop, rows_incl, rows_cell, first, width):
        """`compact`, in blocks of rows where its (rows, width, n_words) search is large."""
        r = rows_words.shape[0]
        n_blocks = 1
        if n_words > _UNROLL_WORDS:
            n_blocks = min(r, -(-r * width * n_words // _MAX_TEST_ENTRIES))
        # padding rows: no hits (all-zero words and counts), cell 0
        return _in_row_blocks(lambda *rows: compact(*rows, first, width),
                              (rows_words, rows_pop, rows_incl, rows_cell), (0, 0, 0, 0),
                              n_blocks)

    idx = compact_rows(words, pop, incl, cell, 0, k_max)
    m_tail, k_tail = capacity.tail_rows, capacity.tail_neighbours
    heavy = total > k_max
    n_heavy = jnp.sum(heavy, dtype=jnp.int32)
    if m_tail > 0:
        # the first tail_rows particles with more than max_neighbours neighbours, in order
        tail_ids = jnp.nonzero(heavy, size=m_tail, fill_value=n)[0].astype(jnp.int32)
        safe = jnp.minimum(tail_ids, n - 1)
        tail_idx = compact_rows(words[safe], pop[safe], incl[safe], cell[safe], k_max,
                                k_tail)
        tail_idx = jnp.where((tail_ids < n)[:, None], tail_idx, n)
    else:
        tail_ids = jnp.zeros((0,), jnp.int32)
        tail_idx = jnp.zeros((0, 0), jnp.int32)

    max_candidates = jnp.max(n_cand)
    max_count = jnp.max(total)
    max_occupancy = jnp.max(count[:m])
    max_radius = capacity.radius_factor * jnp.max(h)
    overflow = (
        (max_count > k_max + (k_tail if m_tail > 0 else 0))
        | ((n_heavy > m_tail) if m_tail > 0 else (max_count > k_max))
        | (max_occupancy > capacity.cell_capacity)
        | (max_candidates > t_max)
        | _overflow_geometry(capacity, box, max_radius)
    )
    return NeighbourList(
        idx=idx,
        count=total,
        overflow=overflow,
        max_count=max_count,
        max_occupancy=max_occupancy,
        max_candidates=max_candidates,
        max_radius=max_radius,
        capacity=capacity,
        tail_ids=tail_ids,
        tail_idx=tail_idx,
        max_tail_rows=n_heavy,
    )


def update(nlist: NeighbourList, positions, smoothing_length, box: Box) -> NeighbourList:
    """Rebuild ``nlist`` for new positions / smoothing lengths with the same capacity.

    Same as ``build(nlist.capacity, positions, smoothing_length, box)``; jit-able.
    """
    return build(nlist.capacity, positions, smoothing_length, box)


# --------------------------------------------------------------------------------------
# host-side sizing


def _grid(box: Box, width: float, n_particles: int, max_cells):
    """cells_per_axis with cell widths >= width (host side)."""
    size = np.asarray(box.size, dtype=float)
    if max_cells is None:
        max_cells = max(4 * n_particles, 64)
    width = float(width)
    while True:
        nc = []
        for d in range(box.ndim):
            k = int(np.floor(size[d] / (width * (1.0 + 4 * _WIDTH_TOL)))) if width > 0 else 1
            k = max(k, 1)
            if box.periodic[d] and k < 3:
                k = 1
            nc.append(k)
        if int(np.prod(nc)) <= max_cells:
            return tuple(nc)
        width *= 1.1


@functools.partial(jax.jit, static_argnums=0)
def _wrap_and_bin(cells_per_axis, x, box):
    xw = _wrap(x, box)
    return xw, _bin(cells_per_axis, xw, box)


def _host_counts(cells_per_axis, positions, h, box, factor):
    """Exact (max cell occupancy, max stencil occupancy, max neighbour count) on a grid,
    computed on the host with numpy (same binning and pair arithmetic as `build`), one
    stencil offset at a time so that memory stays O(N * cell occupancy)."""
    xw, cells = _wrap_and_bin(tuple(cells_per_axis), jnp.asarray(positions), box)
    xw, cells = np.asarray(xw), np.asarray(cells)
    r2_own = (factor * np.asarray(h, dtype=xw.dtype)) ** 2
    n = xw.shape[0]
    n_cells = int(np.prod(cells_per_axis))
    counts = np.append(np.bincount(cells, minlength=n_cells), 0)  # + the empty cell
    nbr = _stencil(cells_per_axis, box.periodic)[:n_cells]
    order = np.argsort(cells, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    size = np.asarray(box.size, dtype=xw.dtype)
    neighbours = np.zeros(n, dtype=np.int64)
    for s in range(nbr.shape[1]):
        other = nbr[cells, s]  # (N,) the stencil cell s of every particle
        reps = counts[other]
        a = np.repeat(np.arange(n), reps)
        first = np.repeat(start[other] - np.cumsum(reps) + reps, reps)
        b = order[first + np.arange(a.size)]
        r2 = 0.0
        for d in range(xw.shape[1]):
            diff = xw[a, d] - xw[b, d]
            if box.periodic[d]:
                half = 0.5 * size[d]
                diff = np.where(diff > half, diff - size[d],
                                np.where(diff < -half, diff + size[d], diff))
            r2 = r2 + diff * diff
        hit = (r2 < np.maximum(r2_own[a], r2_own[b])) & (a != b)
        neighbours += np.bincount(a[hit], minlength=n)
    return (max(int(counts.max()), 1), max(int(counts[nbr].sum(axis=1).max()), 1),
            neighbours)


def _round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


def _main_width(counts, multiplier, quantile, n):
    """(max_neighbours, tail_rows, tail_neighbours) for these neighbour counts: one row width
    for all (``multiplier`` times the largest count), or, where that saves pair slots, the
    width of the ``quantile`` count with 10% headroom and tail rows for the crowded few (their
    number times ``multiplier``, at least N/16, and as wide as the largest count needs)."""
    top = int(counts.max()) if counts.size else 0
    full = max(math.ceil(multiplier * top), 1)
    if quantile is None or counts.size == 0:
        return full, 0, 0
    main = max(math.ceil(1.1 * float(np.quantile(counts, quantile))), 1)
    main = _round_up(main, 4)
    if full <= main + 4:
        return full, 0, 0
    crowded = int(np.sum(counts > main))
    rows = min(_round_up(max(math.ceil(multiplier * crowded), math.ceil(n / 16), 8), 8), n)
    width = _round_up(full - main, 4)
    if main * n + rows * width >= full * n:  # no saving
        return full, 0, 0
    return main, rows, width


def _sized_capacity(cells_per_axis, positions, h, box, support, skin, multiplier, minimum=None,
           quantile=None):
    """Count the cell and stencil occupancies and the neighbours exactly on this grid (host
    side, numpy): the capacity with those counts times ``multiplier`` (and at least the
    capacities of ``minimum``, if given); with ``quantile`` the rows are as wide as that
    quantile of the counts (plus headroom) and the crowded rest goes into tail rows."""
    x = jnp.asarray(positions)
    h = jnp.asarray(h, dtype=x.dtype)
    probe = NeighbourCapacity(1, 1, cells_per_axis, support, skin)
    occ, stencil_occ, counts = _host_counts(cells_per_axis, x, h, box, probe.radius_factor)
    n = x.shape[0]
    k, rows, width = _main_width(counts, multiplier, quantile, n)
    c = math.ceil(multiplier * occ)
    t = math.ceil(multiplier * stencil_occ)
    if minimum is not None:
        if rows == 0 and minimum.tail_rows > 0:  # keep the tail layout once chosen
            rows, width = minimum.tail_rows, max(k - minimum.max_neighbours, 4)
            k = minimum.max_neighbours
        k = max(k, minimum.max_neighbours)
        if rows > 0:
            rows = max(rows, minimum.tail_rows)
            width = max(width, minimum.total_neighbours - k)
        else:
            k = max(k, minimum.total_neighbours)
        c = max(c, minimum.cell_capacity)
        t = max(t, minimum.candidates())
    # round up, so that similar states share capacities and hence compiled functions
    k, c, t = _round_up(k, 4), _round_up(c, 2), _round_up(t, 8)
    cap = NeighbourCapacity(k, c, cells_per_axis, support, skin, stencil_capacity=t,
                            tail_rows=rows, tail_neighbours=width).capped(n)
    return cap.replace(stencil_capacity=min(cap.stencil_capacity,
                                            cap.stencil_cells * cap.cell_capacity))


def _sized(cells_per_axis, positions, h, box, support, skin, multiplier, minimum=None,
           quantile=None):
    """`_sized_capacity`, then the list built with it."""
    cap = _sized_capacity(cells_per_axis, positions, h, box, support, skin, multiplier,
                          minimum, quantile)
    return build(cap, jnp.asarray(positions), jnp.asarray(h, dtype=jnp.asarray(positions).dtype),
                 box)


def size(
    positions,
    smoothing_length,
    box: Box,
    *,
    support: float,
    skin: float = 0.1,
    capacity_multiplier: float = 1.5,
    min_cell_width: float | None = None,
    cell_margin: float = 1.0,
    max_cells: int | None = None,
    quantile: float | None = 0.95,
) -> NeighbourCapacity:
    """The `NeighbourCapacity` of a neighbour list for these particles (host side, numpy;
    nothing is compiled). `allocate` is this and `build`.

    The cell width along every axis is at least ``cell_margin * support * (1 + skin) *
    max(h)`` (and at least ``min_cell_width`` if given); the grid is then rounded down to a
    whole number of cells per axis, with a single cell on a periodic axis where fewer than 3
    fit. The default ``cell_margin=1`` keeps the cells as small as possible (fastest); a
    larger margin lets h grow by that factor beyond the skin before the grid (and so the
    compiled shapes) must change. ``max_neighbours`` and ``cell_capacity`` are the counts
    found now times ``capacity_multiplier`` (rounded up).

    Args:
        positions: (N, ndim) positions.
        smoothing_length: (N,) smoothing lengths.
        box: the `Box`.
        support: kernel support radius in units of h (2 cubic spline, 3 quintic).
        skin: relative margin on the search radius (default 0.1).
        capacity_multiplier: headroom factor on the neighbour count and cell occupancy.
        min_cell_width: optional lower bound on the cell width.
        cell_margin: factor (>= 1) on the search radius giving the cell width.
        max_cells: upper bound on the number of cells (default max(4 N, 64)); the cells are
            widened until the grid fits.
        quantile: rows of ``max_neighbours`` slots sized for this quantile of the counts
            (times 1.1), with tail rows for the particles above it, where that saves pair
            slots (0.95); None: every row as wide as the largest count needs.

    Returns:
        The `NeighbourCapacity` (what a static config stores).
    """
    x = np.asarray(positions)
    h = np.asarray(smoothing_length, dtype=x.dtype)
    if x.ndim != 2 or x.shape[1] != box.ndim or h.shape != (x.shape[0],):
        raise ValueError(
            f"neighbours: positions must be (N, {box.ndim}) and h (N,), got {x.shape} and "
            f"{h.shape}"
        )
    if capacity_multiplier < 1.0 or cell_margin < 1.0:
        raise ValueError("neighbours: capacity_multiplier and cell_margin must be >= 1")
    radius = float(support) * (1.0 + float(skin)) * float(np.max(h))
    width = max(radius * cell_margin, float(min_cell_width or 0.0))
    nc = _grid(box, width, x.shape[0], max_cells)
    return _sized_capacity(nc, x, h, box, support, skin, capacity_multiplier,
                           quantile=quantile)


def allocate(positions, smoothing_length, box: Box, *, support: float,
             **kwargs) -> NeighbourList:
    """Size a neighbour list for these particles (`size`, same keyword arguments) and build
    it (host side, not jit-able).

    Returns:
        The built `NeighbourList`; ``.capacity`` is what a static config stores. Its
        ``overflow`` is True only if the periodic box is shorter than twice the search radius.
    """
    cap = size(positions, smoothing_length, box, support=support, **kwargs)
    x = jnp.asarray(positions)
    return build(cap, x, jnp.asarray(smoothing_length, dtype=x.dtype), box)


def reallocate(
    nlist: NeighbourList,
    positions,
    smoothing_length,
    box: Box,
    *,
    capacity_multiplier: float = 1.5,
) -> NeighbourList:
    """Bigger buffers after an overflow (host side, not jit-able).

    Keeps the cell grid if it is still fine enough for the current h, and then never shrinks
    ``max_neighbours`` or ``cell_capacity``; otherwise sizes everything afresh like
    `allocate` (with the same support and skin).

    Returns:
        The rebuilt `NeighbourList` for these particles; its ``overflow`` is True only if the
        periodic box is shorter than twice the search radius.
    """
    cap = nlist.capacity
    x = jnp.asarray(positions)
    h = jnp.asarray(smoothing_length, dtype=x.dtype)
    radius = cap.radius_factor * float(jnp.max(h))
    nc = _grid(box, radius, x.shape[0], None)
    widths = np.asarray(box.size, dtype=float) / np.asarray(cap.cells_per_axis, dtype=float)
    keep = all(
        c == 1 or radius * (1.0 + 4 * _WIDTH_TOL) < w
        for c, w in zip(cap.cells_per_axis, widths)
    )
    quantile = 0.95 if cap.tail_rows > 0 else None
    if keep:
        return _sized(cap.cells_per_axis, x, h, box, cap.support, cap.skin,
                      capacity_multiplier, minimum=cap, quantile=quantile)
    return _sized(nc, x, h, box, cap.support, cap.skin, capacity_multiplier,
                  quantile=quantile)


# --------------------------------------------------------------------------------------
# reference


@functools.partial(jax.jit, static_argnums=0)
def _brute_hits(factor, x, h, box):
    """(N, N) bool pair matrix of the criterion, same arithmetic as `build`."""
    xw = _wrap(x, box)
    r2 = 0.0
    for d in range(x.shape[1]):
        diff = xw[:, None, d] - xw[None, :, d]
        if box.periodic[d]:
            diff = _min_image(diff, box.size[d])
        r2 = r2 + diff * diff
    radius2 = (factor * h) ** 2
    return (r2 < jnp.maximum(radius2[:, None], radius2[None, :])) & ~jnp.eye(x.shape[0],
                                                                              dtype=bool)


def brute_force(positions, smoothing_length, box: Box, *, support: float,
                skin: float = 0.1) -> NeighbourList:
    """O(N^2) reference list with the same pair criterion and arithmetic as `build`.

    Rows are sorted ascending, padded with N, K = the largest neighbour count (at least 1).
    For tests and small N (it forms N x N arrays). Its ``overflow`` is True only if a
    periodic axis is shorter than twice the search radius.
    """
    x = jnp.asarray(positions)
    h = jnp.asarray(smoothing_length, dtype=x.dtype)
    n, ndim = x.shape
    factor = float(support) * (1.0 + float(skin))
    hit = _brute_hits(factor, x, h, box)
    hit = np.asarray(hit)
    counts = hit.sum(axis=1)
    k = max(int(counts.max()) if n else 0, 1)
    cols = np.where(hit, np.arange(n)[None, :], n)
    idx = np.sort(cols, axis=1)[:, :k].astype(np.int32)
    cap = NeighbourCapacity(k, max(n, 1), (1,) * ndim, support, skin)
    max_radius = factor * jnp.max(h)
    return NeighbourList(
        idx=jnp.asarray(idx),
        count=jnp.asarray(counts, dtype=jnp.int32),
        overflow=_overflow_geometry(cap, box, max_radius),
        max_count=jnp.asarray(int(counts.max()) if n else 0, dtype=jnp.int32),
        max_occupancy=jnp.asarray(n, dtype=jnp.int32),
        max_candidates=jnp.asarray(n, dtype=jnp.int32),
        max_radius=max_radius,
        capacity=cap,
        tail_ids=jnp.zeros((0,), jnp.int32),
        tail_idx=jnp.zeros((0, 0), jnp.int32),
        max_tail_rows=jnp.asarray(0, jnp.int32),
    )
