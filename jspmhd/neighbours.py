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
   slots, padded) and gather their coordinates and radii into small per-cell tables; where
   the stencil wraps around a periodic axis, the table holds the candidates' periodic images
   next to the cell (x + k L), so that
3. testing every particle against its cell's candidate list (a dense (N, slots)
   computation, in sorted order) needs no minimum image on the axes of 3 or more cells
   (Orszag-Tang 128^2: 22 -> 16 ms per build); the hits are packed into 64-bit words;
4. compact each particle's hit words into its ``K`` slots without sorting: the prefix sum of
   the words' popcounts gives, for every slot, the word that holds it, and a branch-free
   binary search with popcounts gives the bit, i.e. the candidate.

Where the occupancies spread (a dense disc on the grid of its sparse surroundings), the
ordinary rows test the first ``stencil_capacity`` candidates, sized for the typical
stencil, and the particles of "crowded" cells get rows of their own against their whole
stencil (``crowded_rows``, with tables of the crowded cells alone): the same candidates in
the same order, so the same rows as one width for all (the rotor: 9 instead of 17 million
distance tests, a build 4x faster). Where a few particles have large h instead, two grids
(``coarse_cells_per_axis``) keep them out of the fine cells.

Capacities (`NeighbourCapacity`) are sized on the host by `allocate` and grown by
`reallocate` after an overflow. ``overflow`` is True when the list is not to be trusted:

* a cell held more than ``cell_capacity`` particles,
* a cell's 3^ndim stencil held more than ``stencil_capacity`` particles (candidates;
  ``crowded_candidates`` with crowded rows, where more than ``crowded_rows`` particles or
  ``crowded_cells`` occupied cells in stencils above ``stencil_capacity`` overflow too),
* a particle had more than ``max_neighbours`` neighbours (its row then holds only some of
  them; ``count`` still reports the true number),
* the current search radius ``support * (1 + skin) * max(h)`` is not smaller than the cell
  width fixed at allocation (h grew too much), or
* a periodic axis is shorter than twice the search radius: the minimum image is then
  ambiguous (a pair may interact through two images), so callers should raise "box smaller
  than the kernel support"; `allocate` and `reallocate` cannot cure this one.

When ``overflow`` is False the list is exact. The separations are evaluated from the
positions wrapped into the box (``lower + (x - lower) mod L``), as x_a - (x_b + k L) with
the image of x_b nearest to x_a (`_image_separation`; the sizing counts and `brute_force`
round alike), so they may differ from ``Box.displacement`` of the raw positions in the
last bit; only pairs within rounding of the search radius (which includes the skin, so the
kernel vanishes there) can be affected. On an axis of 3 or more cells the stencil image is
the nearest image of every pair within the search radius, which is less than a cell width
and hence less than a third of the box.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from . import _prefix
from ._host import to_device
from ._pairs import materialise
from ._state import Box

__all__ = [
    "NeighbourCapacity",
    "NeighbourList",
    "allocate",
    "brute_force",
    "buffers_overflowed",
    "listed_counts",
    "size",
    "build",
    "grid_fits",
    "grown_capacity",
    "reallocate",
    "update",
]

# Relative tolerance on the cell-width and box-length checks: a search radius within this
# factor of the cell width is treated as too large, so that rounding in the binning can never
# separate two neighbours by more than one cell.
_WIDTH_TOL = 1e-9
#: The default relative skin of the search radius. The list is rebuilt at every evaluation,
#: for the h predicted from dlnrho/dt, so the skin only has to hold the h solve's change from
#: that prediction (at most 1.9% measured on Brio-Wu, Orszag-Tang and the blast wave; a
#: list that h outgrows is marked overflow, and the run gets a wider skin from the host).
#: Pairs in the skin cost work in every pair pass but add nothing (the kernel is zero
#: there): 0.03 instead of 0.1 cuts the slots per particle by 14% on Orszag-Tang 128^2 and
#: the blast wave and by 33% on Brio-Wu.
DEFAULT_SKIN = 0.03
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
        coarse_cells_per_axis: None (default: one grid), or a second, coarser grid whose
            cells are wider than the largest search radius. Then particles whose search
            radius reaches past a cell of ``cells_per_axis`` (the fine grid) are "wide":
            the fine grid's candidate lists leave them out, every particle also tests the
            wide particles of its coarse cell's stencil, and the wide particles' own rows
            are searched against every particle of their coarse stencil. The fine cells then
            follow the typical h, and a few particles with large h (a hot, rarefied region)
            do not make every particle test the candidates of cells sized for them.
        wide_rows: (two grids) the most wide particles.
        wide_candidates: (two grids) the most wide particles in one coarse cell's stencil.
        coarse_candidates: (two grids) the most particles in one coarse cell's stencil
            (the candidates of a wide particle's row).
        crowded_rows: (one grid) the most particles in "crowded" cells, whose stencil holds
            more than ``stencil_capacity`` candidates (0, the default: none may). Their rows
            are searched against up to ``crowded_candidates`` candidates on their own, so
            that ``stencil_capacity`` can follow the typical stencil and a dense region (the
            rotor's disc, 10x denser than its surroundings) does not make every particle
            test the candidates of its cells.
        crowded_candidates: (crowded rows) the most particles in one crowded cell's stencil.
        crowded_cells: (crowded rows) the most crowded cells that hold particles.
    """

    max_neighbours: int = eqx.field(static=True)
    cell_capacity: int = eqx.field(static=True)
    cells_per_axis: tuple[int, ...] = eqx.field(static=True)
    support: float = eqx.field(static=True)
    skin: float = eqx.field(static=True)
    stencil_capacity: int | None = eqx.field(static=True)
    tail_rows: int = eqx.field(static=True)
    tail_neighbours: int = eqx.field(static=True)
    coarse_cells_per_axis: tuple[int, ...] | None = eqx.field(static=True)
    wide_rows: int = eqx.field(static=True)
    wide_candidates: int = eqx.field(static=True)
    coarse_candidates: int = eqx.field(static=True)
    crowded_rows: int = eqx.field(static=True)
    crowded_candidates: int = eqx.field(static=True)
    crowded_cells: int = eqx.field(static=True)

    def __init__(self, max_neighbours, cell_capacity, cells_per_axis, support, skin=DEFAULT_SKIN,
                 stencil_capacity=None, tail_rows=0, tail_neighbours=0,
                 coarse_cells_per_axis=None, wide_rows=0, wide_candidates=0,
                 coarse_candidates=0, crowded_rows=0, crowded_candidates=0,
                 crowded_cells=0):
        self.max_neighbours = int(max_neighbours)
        self.cell_capacity = int(cell_capacity)
        self.cells_per_axis = tuple(int(c) for c in cells_per_axis)
        self.support = float(support)
        self.skin = float(skin)
        self.stencil_capacity = None if stencil_capacity is None else int(stencil_capacity)
        self.tail_rows = int(tail_rows)
        self.tail_neighbours = int(tail_neighbours) if self.tail_rows > 0 else 0
        self.coarse_cells_per_axis = (None if coarse_cells_per_axis is None
                                      else tuple(int(c) for c in coarse_cells_per_axis))
        self.wide_rows = int(wide_rows)
        self.wide_candidates = int(wide_candidates)
        self.coarse_candidates = int(coarse_candidates)
        self.crowded_rows = int(crowded_rows)
        self.crowded_candidates = int(crowded_candidates) if self.crowded_rows > 0 else 0
        self.crowded_cells = int(crowded_cells) if self.crowded_rows > 0 else 0
        if self.crowded_rows < 0 or (self.crowded_rows > 0 and (
                self.stencil_capacity is None or self.coarse_cells_per_axis is not None
                or self.crowded_candidates <= self.stencil_capacity
                or self.crowded_cells < 1)):
            raise ValueError(
                f"NeighbourCapacity: crowded_rows must be >= 0; where > 0 the list has one "
                f"grid, a stencil_capacity, crowded_candidates > stencil_capacity and "
                f"crowded_cells >= 1, got crowded_rows {self.crowded_rows}, stencil_capacity "
                f"{self.stencil_capacity}, crowded_candidates {self.crowded_candidates}, "
                f"crowded_cells {self.crowded_cells}, coarse grid "
                f"{self.coarse_cells_per_axis}")
        if self.coarse_cells_per_axis is not None and (
                len(self.coarse_cells_per_axis) != len(self.cells_per_axis)
                or min(self.coarse_cells_per_axis) < 1 or self.wide_rows < 1
                or self.wide_candidates < 1 or self.coarse_candidates < 1
                or all(c == 1 for c in self.cells_per_axis)):
            raise ValueError(
                f"NeighbourCapacity: a coarse grid {self.coarse_cells_per_axis} needs one "
                f"entry per axis, a fine grid with more than one cell, and wide_rows, "
                f"wide_candidates and coarse_candidates >= 1, got {self.wide_rows}, "
                f"{self.wide_candidates} and {self.coarse_candidates}")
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
    def two_grids(self) -> bool:
        """True if the list is built on a fine and a coarse grid (``coarse_cells_per_axis``)."""
        return self.coarse_cells_per_axis is not None

    @property
    def crowded(self) -> bool:
        """True if the list has rows for crowded cells (``crowded_rows``)."""
        return self.crowded_rows > 0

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
        if self.two_grids:
            limits.update(wide_rows=n, wide_candidates=n, coarse_candidates=n)
        if self.crowded:
            limits.update(crowded_rows=n, crowded_candidates=n,
                          crowded_cells=int(np.prod(self.cells_per_axis)))
        changes = {k: min(getattr(self, k), v) for k, v in limits.items()}
        if self.crowded and changes["crowded_candidates"] <= changes["stencil_capacity"]:
            # (capped at n, the crowded rows would hold no more than the others: one width)
            changes.update(crowded_rows=0, crowded_candidates=0, crowded_cells=0)
        return self.replace(**changes)

    def candidates(self) -> int:
        """Candidate slots of an ordinary row: ``stencil_capacity``, capped at (stencil
        cells) * ``cell_capacity``."""
        full = self.stencil_cells * self.cell_capacity
        return full if self.stencil_capacity is None else min(self.stencil_capacity, full)

    def most_candidates(self) -> int:
        """The most candidates one cell's stencil may hold: ``crowded_candidates`` with
        crowded rows (capped at (stencil cells) * ``cell_capacity``), else `candidates`."""
        if not self.crowded:
            return self.candidates()
        return min(self.crowded_candidates, self.stencil_cells * self.cell_capacity)

    def distance_tests(self, n: int) -> int:
        """Distance tests of one build for ``n`` particles on the (fine) grid: ``n``
        ordinary rows and the crowded rows (the coarse grid's tests not included)."""
        return n * self.candidates() + self.crowded_rows * self.most_candidates()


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
        max_wide_rows, max_wide_candidates, max_coarse_candidates: int32 scalars (two
            grids, else 0): the number of wide particles, the most wide particles in a
            coarse cell's stencil, the most particles in a wide particle's coarse stencil.
        max_crowded_rows: int32 scalar (crowded rows, else 0): the number of particles in
            crowded cells (whose stencil holds more than ``stencil_capacity`` candidates).
        max_crowded_cells: int32 scalar (crowded rows, else 0): the number of crowded cells
            that hold particles.
        max_h_growth: float scalar, the largest relative growth of h beyond the h the list
            was built for, in a density solve on it (0 from `build`; set by
            `jspmhd.equations`). A value at ``skin`` means the solve was stopped by the skin.
        max_halo_shortfall: float scalar, in a slab decomposition over several devices
            (`jspmhd.sharding`) how far the halo falls short of the search radius (> 0: a
            neighbour may be on a device that is not seen, the list overflows and the
            particles are re-sorted); 0 from `build`.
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
    max_wide_rows: Array
    max_wide_candidates: Array
    max_coarse_candidates: Array
    max_crowded_rows: Array
    max_crowded_cells: Array
    max_h_growth: Array
    max_halo_shortfall: Array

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


def _strides(cells_per_axis) -> np.ndarray:
    """Row-major strides (ndim,) int64 of the flat cell index over ``cells_per_axis``."""
    nc = tuple(cells_per_axis)
    return np.cumprod((1,) + nc[::-1])[:-1][::-1]


def _stencil(cells_per_axis, periodic, xp=np):
    """(M + 1, S) int32 table of the stencil cells of every cell, with ``xp`` numpy (host)
    or jax.numpy (computed in the graph from an iota, so that no large constant is embedded
    in the program). Index M is an empty cell: used where the stencil leaves an open axis,
    and row M is all M. Column S // 2 is the cell itself."""
    nc = tuple(cells_per_axis)
    m = int(np.prod(nc))
    strides = _strides(nc)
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


def _image_axes(cells_per_axis, periodic):
    """The periodic axes on which a stencil of ``cells_per_axis`` resolves the periodic
    images (3 or more cells; a single cell holds the whole axis and needs the minimum
    image)."""
    return tuple(bool(p) and c >= 3 for p, c in zip(periodic, cells_per_axis))


def _layout(t: int):
    """Static layout of a particle's ``t`` candidate slots and of its packed hit words.

    The ``t`` candidate slots (e.g. the contents of the stencil cells, concatenated in stencil
    order) are spread evenly over ``n_words = ceil(t / 64)`` 64-bit words (32-bit words with
    x64 off) of ``bits`` bits,
    each made of one or two chunks of ``chunk <= 32`` bits (so that no reduction is longer
    than 32, which XLA:CPU would rewrite into a slow reduce-window); bit ``b`` of word ``w``
    is candidate ``w * bits + b``.

    Returns:
        dict with n_slots (= n_words * bits >= t), chunk, n_words and bits.
    """
    n_words = math.ceil(t / _word_bits())
    per_word = math.ceil(math.ceil(t / n_words) / 32)  # chunks per word: 1 or 2
    chunk = math.ceil(t / (n_words * per_word))
    return dict(n_slots=n_words * per_word * chunk, chunk=chunk, n_words=n_words,
                bits=per_word * chunk)


def _cell_widths(cells_per_axis, box: Box, xp=jnp):
    return box.size / xp.asarray(cells_per_axis, dtype=box.size.dtype)


def _bin(cells_per_axis, xw, box: Box, xp=jnp):
    """Flat cell index (N,) int32 of wrapped positions xw (N, ndim); clamped into the grid
    (``xp=np``: in numpy, with a `_HostBox`)."""
    nc = tuple(cells_per_axis)
    w = _cell_widths(nc, box, xp)
    ci = xp.nan_to_num(xp.floor((xw - box.lower) / w))  # NaN (a broken state): cell 0
    ci = xp.clip(ci, 0, xp.asarray(nc, dtype=ci.dtype) - 1).astype(np.int32)
    strides = _strides(nc).astype(np.int32)
    return xp.sum(ci * xp.asarray(strides), axis=-1, dtype=np.int32)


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


def _wrap(x, box: Box, xp=jnp):
    """Positions (N, ndim) wrapped into the box on periodic axes (lower + (x - lower) mod L,
    with the mod as a floor, cheaper than ``jnp.mod``); [lower, upper] up to rounding
    (``xp=np``: in numpy, with a `_HostBox`)."""
    if not any(box.periodic):
        return x
    rel = x - box.lower
    wrapped = box.lower + (rel - box.size * xp.floor(rel / box.size))
    return xp.where(xp.asarray(box.periodic), wrapped, x)


def _image_count(d, length, xp=jnp):
    """k in {-1, 0, 1} (d's dtype) such that xb + k L is the periodic image of xb nearest to
    xa, for d = xa - xb of wrapped coordinates."""
    half = 0.5 * length
    return xp.where(d > half, 1.0, xp.where(d < -half, -1.0, 0.0)).astype(d.dtype)


def _image_separation(xa, xb, length, xp=jnp):
    """xa - xb' for wrapped coordinates, xb' the periodic image of xb nearest to xa: the
    image is taken first (xb + k L, `_image_count`) and then subtracted, the arithmetic of
    the stencil's image tables (`_candidate_coordinates`), so that the build, the sizing
    counts and `brute_force` round every pair alike."""
    return xa - (xb + _image_count(xa - xb, length, xp) * length)


def _overflow_geometry(cells_per_axis, box: Box, max_radius):
    """True if the search radius is too large for the cell grid or the periodic box."""
    w = _cell_widths(cells_per_axis, box)
    bad = jnp.zeros((), dtype=bool)
    r = max_radius * (1.0 + _WIDTH_TOL)
    for d, n in enumerate(cells_per_axis):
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


def _stencil_table(cells_per_axis, periodic):
    """The (M + 1, S) stencil table of `_stencil`: a constant if small, else computed in the
    graph."""
    nc = tuple(cells_per_axis)
    s = 3 ** sum(c > 1 for c in nc)
    if (int(np.prod(nc)) + 1) * s <= _MAX_CONSTANT:
        return jnp.asarray(_stencil(nc, periodic))
    return _stencil(nc, periodic, jnp)


def _sort_by_cell(cells_per_axis, xw, box: Box):
    """Bin wrapped positions (N, ndim) into a grid and sort them by cell (one integer-key
    sort). Returns (cell (N,) of each particle, order (N,) particle at each sorted position,
    cell_s (N,) cell of each sorted position, count (M + 1,) particles per cell (the last
    entry is the empty cell, 0), start (M + 1,) first sorted position of each cell,
    sorted_pos (N,) sorted position of each particle)."""
    n = xw.shape[0]
    m = int(np.prod(cells_per_axis))
    cell = _bin(cells_per_axis, xw, box)
    iota = jnp.arange(n, dtype=jnp.int32)
    key_dtype = jnp.int32 if (m + 1) * n < 2**31 else jnp.int64
    key = jax.lax.sort(cell.astype(key_dtype) * n + iota, is_stable=False)
    order = (key % n).astype(jnp.int32)
    cell_s = (key // n).astype(jnp.int32)
    count = jnp.zeros(m + 1, jnp.int32).at[cell].add(1)
    start = _prefix.cumsum(count) - count
    sorted_pos = jnp.zeros(n, jnp.int32).at[order].set(iota)
    return cell, order, cell_s, count, start, sorted_pos


def _candidate_coordinates(coords, cand, cells_per_axis, box: Box, row_cells=None):
    """Per axis, the (M + 1, slots) table ``coords[d][cand]`` of the candidates' wrapped
    coordinates (row r: the stencil of cell r; with ``row_cells`` (R,), of cell
    ``row_cells[r]``), on the `_image_axes` moved to the periodic image nearest to the
    centre of the row's cell: x + k L, k in {-1, 0, 1}.

    For a pair within the search radius (less than a cell width w, and L >= 3 w) that image
    is the one nearest to the row's particle too (within 1.5 w of the centre; the other
    images lie at least L - 1.5 w away), so the table holds the very x_b + k L of
    `_image_separation`."""
    nc = tuple(cells_per_axis)
    strides = _strides(nc)
    rows = (jnp.arange(int(np.prod(nc)) + 1, dtype=jnp.int32)  # the last: the empty cell
            if row_cells is None else row_cells)
    widths = _cell_widths(nc, box)
    out = []
    for d, on in enumerate(_image_axes(nc, box.periodic)):
        x = coords[d][cand]
        if on:
            centre = box.lower[d] + ((rows // int(strides[d])) % nc[d] + 0.5) * widths[d]
            x = x + _image_count(centre.astype(x.dtype)[:, None] - x, box.size[d]) * box.size[d]
        out.append(x)
    return out


def _stencil_contents(nbr, count, start, n_slots: int, t_max: int, sentinel: int):
    """The contents of every row's stencil cells, concatenated in stencil order.

    Args: nbr (R, S) stencil cells of each row (`_stencil`); count, start (M + 1,) per cell
    (of some cell-sorted array); n_slots >= t_max slots per row, of which the first t_max
    may be filled; sentinel: the index of the padding.

    Returns: (positions in the sorted array (R, n_slots) padded with ``sentinel``, the number
    of particles in each row's stencil (R,), where each stencil cell begins (R, S))."""
    rows, n_sten = nbr.shape
    sten_count = count[nbr]
    sten_end = _prefix.cumsum(sten_count, axis=1)
    sten_begin = sten_end - sten_count
    n_cand = sten_end[:, -1]
    tt = jnp.arange(n_slots, dtype=jnp.int32)[None, :]
    offset = start[nbr] - sten_begin  # candidate t in stencil cell s is at offset[s] + t
    first = jnp.broadcast_to(offset[:, :1], (rows, n_slots))
    for j in range(1, n_sten):
        first = jnp.where(tt >= sten_begin[:, j : j + 1], offset[:, j : j + 1], first)
    valid = tt < jnp.minimum(n_cand, t_max)[:, None]
    return jnp.where(valid, first + tt, sentinel), n_cand, sten_begin


def _hit_words(layout, box: Box, tables, own_x, own_r, own_t, own_cells, imaged):
    """Hit words (R, n_words) of R particles against their candidates.

    ``tables`` is a list of sections, each (coordinates: one (C + 1, slots) table per axis,
    radii^2 (C + 1, slots)) with a whole number of ``layout["bits"]``-bit words of slots; row
    r's candidates in section i are its row ``own_cells[i][r]``, and its hit words are those
    of the sections side by side. A pair is a hit where r^2 < max(R_a^2, R_b^2), except at
    slot ``own_t`` of the first section (the particle itself). Each section is tested and
    packed on its own, so that XLA fuses its gathers into the test (a concatenation of the
    sections' candidates would be materialised). ``imaged[i]`` (one bool per axis): the
    periodic axes on which section i's coordinates are already the images next to the row's
    cell (`_image_axes`), so that the separation needs no minimum image there."""
    chunk, bits = layout["chunk"], layout["bits"]
    rows = own_r.shape[0]
    wd = _word_dtype()
    # chunks (<= 32 bits) packed in 32-bit lanes, twice as many per vector as 64-bit ones
    shifts = jnp.left_shift(jnp.uint32(1), jnp.arange(chunk, dtype=jnp.uint32))
    per_word = bits // chunk
    out = []
    for i, ((tab_x, tab_r), cells) in enumerate(zip(tables, own_cells)):
        n_slots = tab_r.shape[1]
        r2 = 0.0
        for d in range(len(own_x)):
            if box.periodic[d] and not imaged[i][d]:
                diff = _image_separation(own_x[d][:, None], tab_x[d][cells], box.size[d])
            else:
                diff = own_x[d][:, None] - tab_x[d][cells]
            r2 = r2 + diff * diff
        hit = r2 < jnp.maximum(own_r[:, None], tab_r[cells])
        if i == 0:
            hit = hit & (jnp.arange(n_slots, dtype=jnp.int32)[None, :] != own_t[:, None])
        # pack into words: chunks of <= 32 bits, then per_word chunks per word
        hit = hit.reshape(rows, n_slots // chunk, chunk)
        pieces = jnp.sum(jnp.where(hit, shifts, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)
        pieces = pieces.reshape(rows, n_slots // bits, per_word).astype(wd)
        words = pieces[..., 0]
        for q in range(1, per_word):
            words = words | (pieces[..., q] << wd(q * chunk))
        out.append(words)
    return out[0] if len(out) == 1 else jnp.concatenate(out, axis=1)


def _compact(layout, lookup, n, rows_words, rows_keys, first: int, width: int):
    """Slots first .. first + width - 1 of R rows of hit words: neighbour ids (R, width),
    padded with ``n``. ``lookup(rows_keys, flat)`` maps each row's candidate slots (R, width)
    to particle ids; rows_keys is a tuple of (R,) arrays it needs (e.g. the rows' cells).

    No sorting: the prefix sum of the words' popcounts gives, for every slot, the word that
    holds it, and a branch-free binary search with popcounts the bit."""
    n_slots, n_words, bits = layout["n_slots"], layout["n_words"], layout["bits"]
    rows_pop = jax.lax.population_count(rows_words).astype(jnp.int32)
    rows_incl = _prefix.cumsum(rows_pop, axis=-1)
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
    if r > 0:  # the slots' candidates into a buffer: the search above, without the lookup's
        flat = materialise(flat, rows_incl[0, -1] >= 0)  # gather, vectorises (4x faster)
    return jnp.where(kk < rows_incl[:, -1:], lookup(rows_keys, flat), n).astype(jnp.int32)


def _compact_rows(layout, lookup, n, rows_words, rows_keys, first: int, width: int):
    """`_compact`, in blocks of rows where its (rows, width, n_words) search is large."""
    r = rows_words.shape[0]
    n_blocks = 1
    if layout["n_words"] > _UNROLL_WORDS:
        n_blocks = min(r, -(-r * width * layout["n_words"] // _MAX_TEST_ENTRIES))
    # padding rows: no hits (all-zero words), keys 0
    return _in_row_blocks(lambda w, keys: _compact(layout, lookup, n, w, keys, first, width),
                          (rows_words, rows_keys), (0, tuple(0 for _ in rows_keys)), n_blocks)


def _table_lookup(table, n_slots):
    """A `_compact` lookup into one (C + 1, n_slots) id table, keyed by the rows' cells."""
    flat_table = table.reshape(-1)

    def lookup(keys, flat):
        return flat_table[keys[0][:, None] * n_slots + flat]

    return lookup


def _two_section_lookup(fine_ids, wide_ids):
    """A `_compact` lookup into two id tables side by side, (C + 1, S1) keyed by the rows'
    fine cells and (C2 + 1, S2) keyed by their coarse cells: slot s < S1 is in the first."""
    n_fine, n_wide = fine_ids.shape[1], wide_ids.shape[1]
    fine = _table_lookup(fine_ids, n_fine)
    wide = _table_lookup(wide_ids, n_wide)

    def lookup(keys, flat):
        in_fine = flat < n_fine
        return jnp.where(in_fine, fine(keys[:1], jnp.minimum(flat, n_fine - 1)),
                         wide(keys[1:], jnp.clip(flat - n_fine, 0, n_wide - 1)))

    return lookup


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
    grids = (capacity.cells_per_axis,) + ((capacity.coarse_cells_per_axis,)
                                          if capacity.two_grids else ())
    for nc in grids:
        if any(p and c == 2 for p, c in zip(box.periodic, nc)):
            raise ValueError(
                f"neighbours: cells_per_axis {nc}: a periodic axis needs 1 or at least 3 "
                "cells (with 2 its stencil would hold the same cell twice)"
            )
    two = capacity.two_grids
    m = int(np.prod(capacity.cells_per_axis))
    k_max = capacity.max_neighbours
    t_max = capacity.candidates()
    radius = capacity.radius_factor * h
    r2 = radius**2
    xw = _wrap(x, box)

    # 1. the (fine) grid: sort by cell; every cell's candidate list is the contents of its
    #    3^ndim stencil cells (sorted positions, padded with the sentinel N)
    cell, order, cell_s, count, start, sorted_pos = _sort_by_cell(capacity.cells_per_axis, xw,
                                                                  box)
    nbr = _stencil_table(capacity.cells_per_axis, box.periodic)
    imaged = _image_axes(capacity.cells_per_axis, box.periodic)
    lay = _layout(t_max)
    n_fine = lay["n_slots"]
    if two:  # a second section of whole words of the same width: the wide candidates
        t_wide = capacity.wide_candidates
        slots_w = lay["bits"] * math.ceil(t_wide / lay["bits"])
        lay = dict(lay, n_words=lay["n_words"] + slots_w // lay["bits"],
                   n_slots=n_fine + slots_w)
    cand, n_cand, sten_begin = _stencil_contents(nbr, count, start, n_fine, t_max, n)
    cand = materialise(cand, n_cand[0] >= 0)  # computed once, not in each table below
    ids = _append(order, n)
    xs = [_append(xw[:, d][order], jnp.inf) for d in range(ndim)]  # sorted, + sentinel
    rs = _append(r2[order], 0.0)
    if two:
        # particles whose search radius reaches past a fine cell are "wide": the fine tables
        # leave them out (their coordinates at infinity, radius 0) and they are searched on
        # the coarse grid instead, so that a few large h do not widen every fine cell
        widths = _cell_widths(capacity.cells_per_axis, box)
        limit = jnp.min(jnp.stack([widths[d] for d, c in enumerate(capacity.cells_per_axis)
                                   if c > 1]))
        wide = radius * (1.0 + _WIDTH_TOL) >= limit
        wide_s = _append(wide[order], False)
        xs_fine = [jnp.where(wide_s, jnp.inf, xs[d]) for d in range(ndim)]
        rs_fine = jnp.where(wide_s, 0.0, rs)
    else:
        xs_fine, rs_fine = xs, rs
    fine_table = (_candidate_coordinates(xs_fine, cand, capacity.cells_per_axis, box),
                  rs_fine[cand])
    tables, cand_id, xs, rs = materialise(([fine_table], ids[cand], xs, rs), n_cand[0] >= 0)
    # the particle itself is candidate t_self of its own cell (the centre stencil cell)
    iota = jnp.arange(n, dtype=jnp.int32)
    t_self = sten_begin[cell_s, nbr.shape[1] // 2] + iota - start[cell_s]
    own_cells = [cell_s]
    lookup = _table_lookup(cand_id, n_fine)

    if two:
        # 2. the coarse grid (cells wider than the largest search radius): the wide
        #    particles in each coarse cell's stencil (a second candidate section of every
        #    row: the wide partners of narrow particles), and all particles in it (the
        #    candidates of the wide particles' own rows)
        nc_c = capacity.coarse_cells_per_axis
        m_c = int(np.prod(nc_c))
        cell_c, order_c, cell_cs, count_c, start_c, sorted_pos_c = _sort_by_cell(nc_c, xw, box)
        nbr_c = _stencil_table(nc_c, box.periodic)
        imaged_c = _image_axes(nc_c, box.periodic)
        w_rows = capacity.wide_rows
        # the wide particles in coarse-cell order (padded with N), and their coarse cells
        wsel, n_wide = _prefix.first_true(wide[order_c], w_rows, n)
        w_valid = wsel < n
        w_ids = jnp.where(w_valid, order_c[jnp.minimum(wsel, n - 1)], n)
        w_cell = jnp.where(w_valid, cell_cs[jnp.minimum(wsel, n - 1)], m_c)
        count_w = jnp.zeros(m_c + 1, jnp.int32).at[w_cell].add(w_valid.astype(jnp.int32))
        start_w = _prefix.cumsum(count_w) - count_w
        cand_w, n_cand_w, _ = _stencil_contents(nbr_c, count_w, start_w, slots_w, t_wide,
                                                w_rows)
        safe_w = jnp.minimum(w_ids, n - 1)
        wx = [_append(jnp.where(w_valid, xw[safe_w, d], jnp.inf), jnp.inf)
              for d in range(ndim)]
        wr = _append(jnp.where(w_valid, r2[safe_w], 0.0), 0.0)
        wid = _append(w_ids, n)
        tables.append(materialise(
            (_candidate_coordinates(wx, cand_w, nc_c, box), wr[cand_w]),
            n_cand_w[0] >= 0))
        cand_w_id = materialise(wid[cand_w], n_cand_w[0] >= 0)
        own_cells.append(cell_c[order])
        lookup = _two_section_lookup(cand_id, cand_w_id)

    # 3. distances, particles in sorted order against their candidates: (N, n_slots),
    #    packed into hit words (N, n_words); in blocks of rows where (N, n_slots) is large
    own = ([xs[d][:n] for d in range(ndim)], rs[:n], t_self, own_cells)
    # padding rows: at infinity with radius 0 in the empty cells (no hits)
    fills = ([jnp.inf] * ndim, 0.0, -1, [m] + ([m_c] if two else []))
    words = _in_row_blocks(
        lambda ox, orr, ot, oc: _hit_words(lay, box, tables, ox, orr, ot, oc,
                                           [imaged] + ([imaged_c] if two else [])),
        own, fills,
        -(-n * lay["n_slots"] // _MAX_TEST_ENTRIES))
    # 4. per particle (original order): compaction of the hit bits into K slots
    words = words[sorted_pos]  # (N, n_words)
    keys = (cell,) + ((cell_c,) if two else ())
    total = jnp.sum(jax.lax.population_count(words).astype(jnp.int32), axis=-1,
                    dtype=jnp.int32)

    def main_rows(sel, first, width):
        return _compact_rows(lay, lookup, n, words[sel], tuple(k[sel] for k in keys), first,
                             width)

    idx = _compact_rows(lay, lookup, n, words, keys, 0, k_max)
    extra = {}
    if two:
        # 5. the wide particles' own rows: against every particle in their coarse stencil
        t_coarse = capacity.coarse_candidates
        lay_c = _layout(t_coarse)
        cand_c, n_cand_c, sten_begin_c = _stencil_contents(nbr_c, count_c, start_c,
                                                           lay_c["n_slots"], t_coarse, n)
        xs_c = [_append(xw[:, d][order_c], jnp.inf) for d in range(ndim)]
        rs_c = _append(r2[order_c], 0.0)
        coarse_tables, coarse_id = materialise(
            ([(_candidate_coordinates(xs_c, cand_c, nc_c, box), rs_c[cand_c])],
             _append(order_c, n)[cand_c]), n_cand_c[0] >= 0)
        t_self_c = jnp.where(
            w_valid,
            sten_begin_c[w_cell, nbr_c.shape[1] // 2] + wsel - start_c[w_cell], -1)
        w_words = _in_row_blocks(
            lambda ox, orr, ot, oc: _hit_words(lay_c, box, coarse_tables, ox, orr, ot, oc,
                                               [imaged_c]),
            ([wx[d][:w_rows] for d in range(ndim)], wr[:w_rows], t_self_c, [w_cell]),
            ([jnp.inf] * ndim, 0.0, -1, [m_c]),
            -(-w_rows * lay_c["n_slots"] // _MAX_TEST_ENTRIES))
        lookup_c = _table_lookup(coarse_id, lay_c["n_slots"])
        w_total = jnp.sum(jax.lax.population_count(w_words).astype(jnp.int32), axis=-1,
                          dtype=jnp.int32)
        w_idx = _compact_rows(lay_c, lookup_c, n, w_words, (w_cell,), 0, k_max)
        # the wide rows replace the (partial) fine rows of the same particles
        idx = idx.at[w_ids].set(w_idx, mode="drop")
        total = total.at[w_ids].set(w_total, mode="drop")
        w_slot = jnp.full((n + 1,), w_rows, jnp.int32).at[w_ids].set(
            jnp.arange(w_rows, dtype=jnp.int32))[:n]
        extra = dict(
            max_wide_rows=n_wide,
            max_wide_candidates=jnp.max(n_cand_w),
            max_coarse_candidates=jnp.max(jnp.where(w_valid, n_cand_c[w_cell], 0)),
        )

    n_crowded = n_crowded_cells = jnp.zeros((), jnp.int32)
    crowded = capacity.crowded
    if crowded:
        # 6. the crowded rows (one grid): the particles of cells whose stencil holds more
        #    than t_max candidates (their ordinary rows above saw only the first t_max),
        #    searched against their whole stencil on their own, in sorted order; the same
        #    candidates in the same order, hence the rows of a list t_c wide. The tables of
        #    the whole stencils are made for the crowded cells alone (and an empty one)
        t_c, c_rows, c_cells = (capacity.most_candidates(), capacity.crowded_rows,
                                capacity.crowded_cells)
        lay_cr = _layout(t_c)
        crowded_cell = n_cand > t_max  # (M + 1,)
        sel_cells, n_crowded_cells = _prefix.first_true(crowded_cell[:m] & (count[:m] > 0),
                                                        c_cells, m + 1)
        table_cells = _append(jnp.minimum(sel_cells, m), m)  # (c_cells + 1,), padded: empty
        c_cand, _, _ = _stencil_contents(nbr[table_cells], count, start, lay_cr["n_slots"],
                                         t_c, n)
        c_tables, c_cand_id = materialise(
            ([(_candidate_coordinates(xs, c_cand, capacity.cells_per_axis, box, table_cells),
               rs[c_cand])], ids[c_cand]), c_cand[0, 0] >= 0)
        # the table row of each cell: its rank among the crowded cells (else the empty row)
        table_row = jnp.full((m + 1,), c_cells, jnp.int32).at[sel_cells].set(
            jnp.arange(c_cells, dtype=jnp.int32), mode="drop")
        csel, n_crowded = _prefix.first_true(crowded_cell[cell_s], c_rows, n)
        c_valid = csel < n
        safe_c = jnp.minimum(csel, n - 1)
        c_cell = table_row[jnp.where(c_valid, cell_s[safe_c], m)]
        c_words = _in_row_blocks(
            lambda ox, orr, ot, oc: _hit_words(lay_cr, box, c_tables, ox, orr, ot, oc,
                                               [imaged]),
            ([jnp.where(c_valid, xs[d][safe_c], jnp.inf) for d in range(ndim)],
             jnp.where(c_valid, rs[safe_c], 0.0), jnp.where(c_valid, t_self[safe_c], -1),
             [c_cell]),
            ([jnp.inf] * ndim, 0.0, -1, [c_cells]),
            -(-c_rows * lay_cr["n_slots"] // _MAX_TEST_ENTRIES))
        lookup_cr = _table_lookup(c_cand_id, lay_cr["n_slots"])
        c_total = jnp.sum(jax.lax.population_count(c_words).astype(jnp.int32), axis=-1,
                          dtype=jnp.int32)
        # (their tail slots too, in the same compaction: one compiled search, not two)
        c_idx = _compact_rows(lay_cr, lookup_cr, n, c_words, (c_cell,), 0,
                              k_max + capacity.tail_neighbours)
        c_idx, c_tail_rows = c_idx[:, :k_max], c_idx[:, k_max:]
        c_row = jnp.arange(c_rows, dtype=jnp.int32)
        # the crowded rows replace the (partial) ordinary rows of the same particles
        c_ids = jnp.where(c_valid, order[safe_c], n)
        idx = idx.at[c_ids].set(c_idx, mode="drop")
        total = total.at[c_ids].set(c_total, mode="drop")
        c_slot = jnp.full((n + 1,), c_rows, jnp.int32).at[c_ids].set(c_row)[:n]

    m_tail, k_tail = capacity.tail_rows, capacity.tail_neighbours
    heavy = total > k_max
    if m_tail > 0:
        # the first tail_rows particles with more than max_neighbours neighbours, in order
        tail_ids, n_heavy = _prefix.first_true(heavy, m_tail, n)
        safe = jnp.minimum(tail_ids, n - 1)
        tail_idx = main_rows(safe, k_max, k_tail)
        if two:
            ws = jnp.minimum(w_slot[safe], w_rows - 1)
            w_tail = _compact_rows(lay_c, lookup_c, n, w_words[ws], (w_cell[ws],), k_max,
                                   k_tail)
            tail_idx = jnp.where((w_slot[safe] < w_rows)[:, None], w_tail, tail_idx)
        if crowded:
            cs = jnp.minimum(c_slot[safe], c_rows - 1)
            tail_idx = jnp.where((c_slot[safe] < c_rows)[:, None], c_tail_rows[cs], tail_idx)
        tail_idx = jnp.where((tail_ids < n)[:, None], tail_idx, n)
    else:
        tail_ids = jnp.zeros((0,), jnp.int32)
        tail_idx = jnp.zeros((0, 0), jnp.int32)
        n_heavy = jnp.sum(heavy, dtype=jnp.int32)

    max_candidates = jnp.max(n_cand)
    max_count = jnp.max(total)
    max_occupancy = jnp.max(count[:m])
    max_radius = capacity.radius_factor * jnp.max(h)
    stats = dict(max_count=max_count, max_tail_rows=n_heavy, max_occupancy=max_occupancy,
                 max_candidates=max_candidates, max_crowded_rows=n_crowded,
                 max_crowded_cells=n_crowded_cells, **extra)
    searched = capacity.coarse_cells_per_axis if two else capacity.cells_per_axis
    overflow = (buffers_overflowed(capacity, stats)
                | _overflow_geometry(searched, box, max_radius))
    zero = jnp.zeros((), jnp.int32)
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
        max_wide_rows=extra.get("max_wide_rows", zero),
        max_wide_candidates=extra.get("max_wide_candidates", zero),
        max_coarse_candidates=extra.get("max_coarse_candidates", zero),
        max_crowded_rows=n_crowded,
        max_crowded_cells=n_crowded_cells,
        max_h_growth=jnp.zeros((), h.dtype),
        max_halo_shortfall=jnp.zeros((), h.dtype),
    )


def buffers_overflowed(capacity: NeighbourCapacity, stats):
    """Whether a list of ``capacity`` with the statistics ``stats`` (a mapping of the
    `NeighbourList` ``max_*`` names to scalars: arrays in `build`, numbers on the host; a
    missing one counts as 0) overflowed one of its buffers: rows (with the tail rows),
    cells, candidates, crowded rows and cells, wide rows. Its rows are then truncated (the
    grid's own check, h outgrowing the cells, is apart: `grid_fits`)."""
    cap = capacity

    def stat(name):
        return stats.get(name, 0)

    if cap.tail_rows > 0:
        rows = (stat("max_count") > cap.total_neighbours) | (stat("max_tail_rows")
                                                             > cap.tail_rows)
    else:
        rows = stat("max_count") > cap.max_neighbours
    over = (rows | (stat("max_occupancy") > cap.cell_capacity)
            | (stat("max_candidates") > cap.most_candidates()))
    if cap.crowded:
        over = (over | (stat("max_crowded_rows") > cap.crowded_rows)
                | (stat("max_crowded_cells") > cap.crowded_cells))
    if cap.two_grids:
        over = (over | (stat("max_wide_rows") > cap.wide_rows)
                | (stat("max_wide_candidates") > cap.wide_candidates)
                | (stat("max_coarse_candidates") > cap.coarse_candidates))
    return over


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


class _HostBox(NamedTuple):
    lower: np.ndarray
    size: np.ndarray
    periodic: tuple[bool, ...]


def _wrap_and_bin(cells_per_axis, positions, box):
    """Wrapped positions (N, ndim) and flat cell indices (N,) in numpy, with `build`'s
    arithmetic and dtypes (host-side sizing: a compiled version cost a compile per grid,
    50 ms each in a fresh process)."""
    host_box = _HostBox(np.asarray(box.lower), np.asarray(box.size), box.periodic)
    xw = _wrap(np.asarray(positions), host_box, np)
    return xw, _bin(tuple(cells_per_axis), xw, host_box, np)


# above this many candidate pairs (particles times their stencil's occupancy) the neighbour
# counts of the sizing come from a compiled `build` (one compile per grid and occupancy,
# cached on disk) instead of numpy: numpy took 8 s per count for the 3D blast wave's 48^3
# particles (3e8 candidates), the compiled build ~1 s
_COMPILED_COUNT_PAIRS = 2**25


def _occupancies(cells_per_axis, positions, box):
    """Host-side binning on a grid: (wrapped positions (N, ndim), cell of each (N,),
    particles per cell (M + 1,) with the empty cell last, the stencil table (M, S), the
    particles in each cell's stencil (M,))."""
    xw, cells = _wrap_and_bin(cells_per_axis, positions, box)
    n_cells = int(np.prod(cells_per_axis))
    counts = np.append(np.bincount(cells, minlength=n_cells), 0)  # + the empty cell
    nbr = _stencil(cells_per_axis, box.periodic)[:n_cells]
    return xw, cells, counts, nbr, counts[nbr].sum(axis=1)


def _host_counts(cells_per_axis, positions, h, box, factor, pairs=True, rows=None,
                 sample=None):
    """Exact (max cell occupancy, max stencil occupancy, neighbour counts (N,)) on a grid
    (same binning and pair arithmetic as `build`): on the host with numpy, one stencil offset
    at a time so that memory stays O(N * cell occupancy), or for many candidate pairs
    (``_COMPILED_COUNT_PAIRS``) with `build` itself (its ``count``, exact at any row width
    when no cell or stencil overflows). ``rows`` (N,) bool: count only those particles'
    neighbours in numpy (the others' counts are 0). ``sample`` (int): where the count would
    need a compiled `build`, the neighbours of about that many rows (`_sample_rows`) are
    counted in numpy instead and the others' counts are -1 (an estimate of the largest
    count, for a list whose caller checks its overflow)."""
    xw, cells, counts, nbr, stencil_sums = _occupancies(cells_per_axis, positions, box)
    r2_own = (factor * np.asarray(h, dtype=xw.dtype)) ** 2
    n = xw.shape[0]
    n_cells = int(np.prod(cells_per_axis))
    occupancy = max(int(counts.max()), 1)
    stencil_occupancy = max(int(stencil_sums.max()), 1)
    many = pairs and rows is None and (int(np.dot(counts[:n_cells], stencil_sums))
                                       > _COMPILED_COUNT_PAIRS)
    sampled = None
    if many and sample is not None:
        rows = sampled = _sample_rows(np.asarray(h), stencil_sums[cells], sample)
    elif many:
        # support * (1 + skin) = factor: the same radii as the list being sized; capacities
        # rounded up (the counts stay exact) so that similar states share the compiled probe
        probe = NeighbourCapacity(1, _round_up(occupancy, 8), cells_per_axis, factor, 0.0,
                                  stencil_capacity=_round_up(stencil_occupancy, 8))
        from . import _aot  # (imports this module)

        x = to_device(positions)
        args = (probe, x, to_device(h, x.dtype), box)
        count, _ = _aot.compiled("sizing-count", _listed_count, args)
        return occupancy, stencil_occupancy, np.asarray(count(*args)).astype(np.int64)
    order = np.argsort(cells, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    size = np.asarray(box.size, dtype=xw.dtype)
    neighbours = np.zeros(n, dtype=np.int64)
    own = np.arange(n) if rows is None else np.flatnonzero(rows)
    for s in range(nbr.shape[1] if pairs else 0):
        other = nbr[cells[own], s]  # the stencil cell s of every (counted) particle
        reps = counts[other]
        a = np.repeat(own, reps)
        first = np.repeat(start[other] - np.cumsum(reps) + reps, reps)
        b = order[first + np.arange(a.size)]
        r2 = 0.0
        for d in range(xw.shape[1]):
            if box.periodic[d]:
                diff = _image_separation(xw[a, d], xw[b, d], size[d], np)
            else:
                diff = xw[a, d] - xw[b, d]
            r2 = r2 + diff * diff
        hit = (r2 < np.maximum(r2_own[a], r2_own[b])) & (a != b)
        neighbours += np.bincount(a[hit], minlength=n)
    if sampled is not None:
        neighbours = np.where(sampled, neighbours, -1)
    return occupancy, stencil_occupancy, neighbours


def _sample_rows(h, stencil_occupancy, sample: int):
    """(N,) bool: about ``sample`` rows whose neighbour counts estimate the largest one:
    the particles with the largest h and those in the most crowded stencils (a quarter of
    the sample each), and the rest spread evenly over the particles."""
    n = h.shape[0]
    rows = np.zeros(n, bool)
    if n <= sample:
        rows[:] = True
        return rows
    quarter = sample // 4
    rows[np.argpartition(h, n - quarter)[n - quarter:]] = True
    rows[np.argpartition(stencil_occupancy, n - quarter)[n - quarter:]] = True
    rows[np.linspace(0, n - 1, sample - 2 * quarter).astype(np.int64)] = True
    return rows


def _listed_count(capacity, positions, smoothing_length, box):
    """`build`'s neighbour counts (N,) alone (its program without the compaction; kept in
    the program store, so that a rerun's sizing loads it instead of tracing a build)."""
    return build(capacity, positions, smoothing_length, box).count


def listed_counts(idx, positions, smoothing_length, box: Box, factor: float):
    """Neighbour counts (N,) int32 at the search radii ``factor * h``, counted among the
    listed pairs ``idx`` (N, K) (padded with N) of a list built with radii at least as large
    for every particle: the same wrapping and pair arithmetic as `build`, so the counts are
    those that `size` would count (jit-able; a setup counts the run's neighbours on its own
    wider list instead of counting again on the host)."""
    x = _wrap(jnp.asarray(positions), box)
    n = x.shape[0]
    r2_own = jnp.append((factor * jnp.asarray(smoothing_length, x.dtype)) ** 2, 0.0)
    hit = (idx < n) & _within(x[:, None], x[jnp.minimum(idx, n - 1)], r2_own[:n, None],
                              r2_own[idx], box)
    return jnp.sum(hit, axis=1, dtype=jnp.int32)


def _within(xw_a, xw_b, r2_a, r2_b, box: Box):
    """`build`'s pair criterion r^2 < max(R_a^2, R_b^2) for wrapped positions (..., ndim)
    broadcast against each other (nearest image on periodic axes, `_image_separation`) and
    squared radii."""
    r2 = 0.0
    for d in range(xw_a.shape[-1]):
        if box.periodic[d]:
            diff = _image_separation(xw_a[..., d], xw_b[..., d], box.size[d])
        else:
            diff = xw_a[..., d] - xw_b[..., d]
        r2 = r2 + diff * diff
    return r2 < jnp.maximum(r2_a, r2_b)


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


def _wide_counts(cells_per_axis, coarse_cells_per_axis, positions, h, box, factor):
    """(number of wide particles, the most wide particles in one coarse cell's stencil) for
    a fine and a coarse grid (host side, numpy; the same criterion as `build`)."""
    size = np.asarray(box.size, dtype=float)
    limit = min(size[d] / c for d, c in enumerate(cells_per_axis) if c > 1)
    radius = factor * np.asarray(h, dtype=float)
    wide = radius * (1.0 + _WIDTH_TOL) >= limit
    _, cells = _wrap_and_bin(coarse_cells_per_axis, positions, box)
    m_c = int(np.prod(coarse_cells_per_axis))
    per_cell = np.append(np.bincount(np.asarray(cells)[wide], minlength=m_c), 0)
    nbr = _stencil(coarse_cells_per_axis, box.periodic)[:m_c]
    return int(wide.sum()), int(per_cell[nbr].sum(axis=1).max())


def _sized_capacity(cells_per_axis, positions, h, box, support, skin, multiplier, minimum=None,
                    quantile=None, coarse_cells_per_axis=None, counts=None,
                    occupancy_multiplier=None, tail_multiplier=1.0, min_wide_rows=0,
                    wide_stencil=0.5, crowded=True, sample=None):
    """Count the cell and stencil occupancies and the neighbours exactly on this grid (host
    side, numpy): the capacity with those counts times ``multiplier`` (and at least the
    capacities of ``minimum``, if given); with ``quantile`` the rows are as wide as that
    quantile of the counts (plus headroom) and the crowded rest goes into tail rows. With
    ``coarse_cells_per_axis`` a two-grid capacity (`NeighbourCapacity`): the neighbours are
    counted on the coarse grid, the wide particles (at least N/32 rows) and the coarse
    stencils sized too. Given ``counts`` (N,) (the neighbour counts at these radii; -1
    where unknown, counted here), only the occupancies are counted.
    ``occupancy_multiplier`` (default ``multiplier``) sizes the cell and stencil capacities
    instead, and the tail rows are ``tail_multiplier``
    times as wide as the counts need. ``min_wide_rows``: (two grids) at least this many wide
    rows, and ``wide_stencil`` times as many wide candidates (room for particles that become
    wide later). ``crowded``: (one grid) crowded rows where they pay (`_crowded_layout`).
    ``sample``: (with ``quantile=None``) `size`'s ``sampled_counts``."""
    x = np.asarray(positions)  # (host side: numpy, nothing compiled)
    h = np.asarray(h, dtype=x.dtype)
    probe = NeighbourCapacity(1, 1, cells_per_axis, support, skin)
    if counts is not None and np.any(np.asarray(counts) < 0):  # the unknown ones counted
        counts = np.asarray(counts, dtype=np.int64)
        unknown = counts < 0
        searched = (cells_per_axis if coarse_cells_per_axis is None  # (wide enough for
                    else coarse_cells_per_axis)                     # every radius)
        counted = _host_counts(searched, x, h, box, probe.radius_factor, rows=unknown)[2]
        counts = np.where(unknown, counted, counts)
    n = x.shape[0]
    occupancy = multiplier if occupancy_multiplier is None else occupancy_multiplier
    two = {}
    if coarse_cells_per_axis is not None:
        _, coarse_occ, counted = _host_counts(coarse_cells_per_axis, x, h, box,
                                              probe.radius_factor, pairs=counts is None,
                                              sample=sample)
        occ, stencil_occ, _ = _host_counts(cells_per_axis, x, h, box, probe.radius_factor,
                                           pairs=False)
        n_wide, wide_occ = _wide_counts(cells_per_axis, coarse_cells_per_axis, x, h, box,
                                        probe.radius_factor)
        two = dict(coarse_cells_per_axis=coarse_cells_per_axis,
                   wide_rows=max(math.ceil(multiplier * n_wide), math.ceil(n / 32), 8,
                                 int(min_wide_rows)),
                   wide_candidates=max(math.ceil(occupancy * wide_occ), 8,
                                       math.ceil(wide_stencil * min_wide_rows)),
                   coarse_candidates=math.ceil(occupancy * coarse_occ))
        if minimum is not None and minimum.two_grids:
            two = {k: v if k == "coarse_cells_per_axis" else max(v, getattr(minimum, k))
                   for k, v in two.items()}
        two = {k: v if k == "coarse_cells_per_axis" else _round_up(v, 8)
               for k, v in two.items()}
    else:
        occ, stencil_occ, counted = _host_counts(cells_per_axis, x, h, box,
                                                 probe.radius_factor, pairs=counts is None,
                                                 sample=sample)
    counts = counted if counts is None else np.asarray(counts, dtype=np.int64)
    counts = counts[counts >= 0]  # (the counted rows of a sample)
    k, rows, width = _main_width(counts, multiplier, quantile, n)
    width = _round_up(math.ceil(tail_multiplier * width), 4) if rows > 0 else width
    c = math.ceil(occupancy * occ)
    t = math.ceil(occupancy * stencil_occ)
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
        t = max(t, minimum.most_candidates())
    # round up, so that similar states share capacities and hence compiled functions
    k, c, t = _round_up(k, 4), _round_up(c, 2), _round_up(t, 8)
    t = min(t, 3 ** sum(nc > 1 for nc in cells_per_axis) * c)
    layout = {}
    if crowded and not two and (minimum is None or minimum.crowded):
        layout = _crowded_layout(cells_per_axis, x, box, occupancy, multiplier, t, minimum)
    layout.setdefault("stencil_capacity", t)
    cap = NeighbourCapacity(k, c, cells_per_axis, support, skin, tail_rows=rows,
                            tail_neighbours=width, **two, **layout).capped(n)
    if cap.crowded:
        return cap
    return cap.replace(stencil_capacity=min(cap.stencil_capacity,
                                            cap.stencil_cells * cap.cell_capacity))


# crowded rows only where they save at least this many distance tests per build (a table
# entry counted as _TABLE_COST tests: the rotor's per-cell candidate tables, 1025 x 1364
# entries, cost ~25 tests of its hit test per entry; in cache, as Orszag-Tang's 530 x 640,
# ~4): their section is compiled code of its own (the rotor's chunk compiled ~0.8 s longer),
# which a build must repay in a few hundred steps (the rotor saves 20-25 ms per build)
_CROWDED_SAVING = 2**23
_TABLE_COST = 25


def _crowded_layout(cells_per_axis, positions, box, occupancy, multiplier, t_full,
                    minimum=None) -> dict:
    """The crowded rows of a one-grid list (`NeighbourCapacity`'s ``crowded_rows``) as
    capacity fields, or {} where one width of candidate rows is as cheap (host side, numpy).

    The ordinary rows hold ``occupancy`` times a threshold T of the particles' stencil
    occupancies; the particles above T (``multiplier`` times their number now, and their
    cells) get crowded rows of ``t_full`` candidates. T minimises the distance tests plus the
    candidate tables' entries (`_TABLE_COST` tests each) of one build; crowded rows are
    chosen where they save at least half of those and `_CROWDED_SAVING`. With ``minimum``
    (a crowded capacity) the layout is kept and never shrinks; the crowded cells get twice
    the headroom of the rows."""
    _, cells, counts, _, sums = _occupancies(cells_per_axis, positions, box)
    n = cells.shape[0]
    m = int(np.prod(cells_per_axis))
    per_particle = np.sort(sums[cells])
    per_cell = np.sort(sums[counts[:m] > 0])
    thresholds = np.unique(per_particle)
    above = n - np.searchsorted(per_particle, thresholds, side="right")
    above_cells = per_cell.size - np.searchsorted(per_cell, thresholds, side="right")

    def up8(a):
        return (-(-np.asarray(a, dtype=np.int64) // 8)) * 8

    t_main = up8(np.ceil(occupancy * thresholds))
    rows = np.minimum(up8(np.maximum(np.ceil(multiplier * above), 8)), n)
    # (twice the headroom for the cells: a dense region's edge spreads over more cells as
    # it moves, while its particles stay as many: the rotor's crowded cells grow 60 -> 116,
    # its crowded particles 3404 -> 3592)
    n_cells = np.minimum(up8(np.maximum(np.ceil(2.0 * multiplier * above_cells), 8)), m)
    if minimum is not None:
        t_main = np.maximum(t_main, minimum.stencil_capacity)
        rows = np.maximum(rows, minimum.crowded_rows)
        n_cells = np.maximum(n_cells, minimum.crowded_cells)
    cost = n * t_main + rows * t_full + _TABLE_COST * ((m + 1) * t_main + n_cells * t_full)
    one_width = (n + _TABLE_COST * (m + 1)) * t_full
    cost = np.where(t_main < t_full, cost, np.inf)
    best = int(np.argmin(cost))
    if minimum is None and not (cost[best] <= 0.5 * one_width
                                and one_width - cost[best] >= _CROWDED_SAVING):
        return {}
    if not np.isfinite(cost[best]):
        return {}
    return dict(stencil_capacity=int(t_main[best]), crowded_rows=int(rows[best]),
                crowded_candidates=int(t_full), crowded_cells=int(n_cells[best]))


def size(
    positions,
    smoothing_length,
    box: Box,
    *,
    support: float,
    skin: float = DEFAULT_SKIN,
    capacity_multiplier: float = 1.5,
    min_cell_width: float | None = None,
    cell_margin: float = 1.0,
    max_cells: int | None = None,
    quantile: float | None = 0.95,
    fine_quantile: float | None = 0.9,
    neighbour_counts=None,
    occupancy_multiplier: float | None = None,
    tail_multiplier: float = 1.0,
    wide_fraction: float = 0.0,
    wide_stencil: float = 0.5,
    crowded: bool = True,
    sampled_counts: int | None = None,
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

    Where the search radii spread (a hot, rarefied region with large h), the list is built on
    two grids (see `NeighbourCapacity`): a fine grid with cells ``max(cell_margin, 1.2)``
    times the ``fine_quantile`` search radius wide, and the coarse grid above for the few
    particles with larger radii. Two grids are chosen where the fine grid has at least twice
    as many cells and saves at least 2^26 distance tests per build (a hot 3D bubble; in 2D
    the larger compiled step costs more than it saves). ``wide_fraction > 0`` chooses two
    grids wherever the fine grid is finer, with room for that fraction of the particles to
    become wide later: a flow known to rarefy in places (the blast wave's hot bubble) gets a
    coarse grid for its future h (``cell_margin``) and fine cells for the rest
    (``_FINE_MARGIN`` times the ``fine_quantile`` search radius), instead of one grid of
    cells sized for the future h, which every particle would search.

    Args:
        positions: (N, ndim) positions.
        smoothing_length: (N,) smoothing lengths.
        box: the `Box`.
        support: kernel support radius in units of h (2 cubic spline, 3 quintic).
        skin: relative margin on the search radius (default `DEFAULT_SKIN`, 0.03).
        capacity_multiplier: headroom factor on the neighbour count and cell occupancy.
        min_cell_width: optional lower bound on the cell width.
        cell_margin: factor (>= 1) on the search radius giving the cell width.
        max_cells: upper bound on the number of cells (default max(4 N, 64)); the cells are
            widened until the grid fits.
        quantile: rows of ``max_neighbours`` slots sized for this quantile of the counts
            (times 1.1), with tail rows for the particles above it, where that saves pair
            slots (0.95); None: every row as wide as the largest count needs.
        fine_quantile: the quantile of the search radii that sizes the fine grid of two
            grids (0.9); None: always one grid.
        neighbour_counts: the neighbour counts (N,) at these radii, where they are known
            already (`listed_counts` on a wider list), -1 for those counted here; None:
            all counted here.
        occupancy_multiplier: headroom factor on the cell and stencil occupancies only
            (default ``capacity_multiplier``): a flow that compresses needs more there.
        tail_multiplier: factor on the width of the tail rows (1).
        wide_fraction: (0) where > 0, two grids whenever the fine grid is finer, with at
            least ``wide_fraction * N`` wide rows.
        wide_stencil: with ``wide_fraction``, the wide candidates of a coarse stencil are at
            least this fraction of the wide rows (0.5).
        crowded: (one grid) where the stencil occupancies spread (a dense region), crowded
            rows (`NeighbourCapacity.crowded_rows`) where they save at least half of a
            build's distance tests and table entries (True); False: every row tests as many
            candidates as the most crowded stencil needs.
        sampled_counts: (with ``quantile=None``) where counting every particle's neighbours
            would need a compiled `build` (many candidate pairs), count those of about this
            many particles in numpy instead: the largest h, the most crowded stencils and an
            even spread (a first list whose ``overflow`` the caller checks, e.g. the setup's
            h solve); None: every count exact.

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
    if (occupancy_multiplier is not None and occupancy_multiplier < 1.0) or tail_multiplier < 1.0:
        raise ValueError("neighbours: occupancy_multiplier and tail_multiplier must be >= 1")
    if not 0.0 <= wide_fraction <= 1.0 or not 0.0 < wide_stencil <= 1.0:
        raise ValueError(f"neighbours: wide_fraction must be in [0, 1] and wide_stencil in "
                         f"(0, 1], got {wide_fraction} and {wide_stencil}")
    if sampled_counts is not None and (quantile is not None or sampled_counts < 1):
        raise ValueError(f"neighbours: sampled_counts must be a positive int with "
                         f"quantile=None, got {sampled_counts} with quantile={quantile}")
    extra = dict(occupancy_multiplier=occupancy_multiplier, tail_multiplier=tail_multiplier,
                 crowded=crowded, sample=sampled_counts)
    radius = float(support) * (1.0 + float(skin)) * float(np.max(h))
    width = max(radius * cell_margin, float(min_cell_width or 0.0))
    nc = _grid(box, width, x.shape[0], max_cells)
    wide = {}  # the room for particles that become wide later (two grids only)
    if wide_fraction > 0.0:
        fine = _fine_grid(nc, x, h, box, support, skin, 1.0, max_cells,
                          0.9 if fine_quantile is None else fine_quantile, min_saving=0)
        wide = dict(min_wide_rows=math.ceil(wide_fraction * x.shape[0]),
                    wide_stencil=wide_stencil)
    else:
        fine = _fine_grid(nc, x, h, box, support, skin, cell_margin, max_cells, fine_quantile)
    if fine is not None:
        return _sized_capacity(fine, x, h, box, support, skin, capacity_multiplier,
                               quantile=quantile, coarse_cells_per_axis=nc,
                               counts=neighbour_counts, **extra, **wide)
    return _sized_capacity(nc, x, h, box, support, skin, capacity_multiplier,
                           quantile=quantile, counts=neighbour_counts, **extra)


# the fine grid of two grids: cells this much wider than the fine_quantile search radius
# (h may grow that much before a particle counts as wide)
_FINE_MARGIN = 1.2
# two grids only where they save at least this many distance tests per build (estimated
# from the mean cell occupancies): their second section and the wide rows make the compiled
# step larger (measured +5 s of compilation on the 2D blast wave, for 3 ms saved per step
# there), so they pay only where one grid's cells hold hundreds (a hot 3D bubble)
_TWO_GRID_SAVING = 2**26


def _fine_grid(coarse, x, h, box, support, skin, cell_margin, max_cells, fine_quantile,
               min_saving=None):
    """The fine grid of a two-grid list under the ``coarse`` one, or None where one grid is
    as good: the fine grid would not have at least twice as many cells, or would save fewer
    than ``min_saving`` (default ``_TWO_GRID_SAVING``) distance tests per build."""
    min_saving = _TWO_GRID_SAVING if min_saving is None else min_saving
    if fine_quantile is None:
        return None
    radius = float(support) * (1.0 + float(skin)) * np.asarray(h, dtype=float)
    width = max(cell_margin, _FINE_MARGIN) * float(np.quantile(radius, fine_quantile))
    n = x.shape[0]
    fine = _grid(box, width, n, max_cells)
    m_f, m_c = int(np.prod(fine)), int(np.prod(coarse))
    stencil = 3 ** sum(c > 1 for c in coarse)
    saving = n * stencil * (n / m_c - n / m_f)
    if all(c == 1 for c in fine) or m_f < 2 * m_c or saving < min_saving:
        return None
    return fine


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
    """Bigger buffers after an overflow (host side, not jit-able): `grown_capacity` for
    ``nlist.capacity``, and the list built with it.

    Returns:
        The rebuilt `NeighbourList` for these particles; its ``overflow`` is True only if the
        periodic box is shorter than twice the search radius.
    """
    cap = grown_capacity(nlist.capacity, positions, smoothing_length, box,
                         capacity_multiplier=capacity_multiplier)
    x = jnp.asarray(positions)
    return build(cap, x, jnp.asarray(smoothing_length, dtype=x.dtype), box)


def grid_fits(capacity: NeighbourCapacity, box: Box, radius: float,
              margin: float = 1.0) -> bool:
    """Whether the cell grid that ``capacity`` searches (the coarse one where it has two) is
    still fine enough for a search radius: ``radius * margin`` below the cell width on every
    axis of more than one cell (host side).

    Args:
        capacity: the `NeighbourCapacity`.
        box: the `Box`.
        radius: the search radius (support * (1 + skin) * h).
        margin: a factor on the radius (e.g. the growth expected before the next regrid).

    Returns:
        True if the grid still fits.
    """
    cap = capacity
    searched = cap.coarse_cells_per_axis if cap.two_grids else cap.cells_per_axis
    widths = np.asarray(box.size, dtype=float) / np.asarray(searched, dtype=float)
    return all(c == 1 or radius * margin < w for c, w in zip(searched, widths))


def grown_capacity(
    capacity: NeighbourCapacity,
    positions,
    smoothing_length,
    box: Box,
    *,
    capacity_multiplier: float = 1.5,
) -> NeighbourCapacity:
    """The capacity `reallocate` builds with (host side, numpy; nothing is compiled).

    Keeps the cell grid if it is still fine enough for the current h, and then never shrinks
    ``max_neighbours`` or ``cell_capacity``; otherwise sizes everything afresh like `size`
    (with the same support and skin).

    Args:
        capacity: the capacity that overflowed.
        positions, smoothing_length: (N, ndim) and (N,), the particles now.
        box: the `Box`.
        capacity_multiplier: headroom factor on the counts found now.

    Returns:
        The new `NeighbourCapacity`.
    """
    cap = capacity
    x = np.asarray(positions)
    h = np.asarray(smoothing_length, dtype=x.dtype)
    radius = cap.radius_factor * float(np.max(h))
    keep = grid_fits(cap, box, radius, 1.0 + 4 * _WIDTH_TOL)
    quantile = 0.95 if cap.tail_rows > 0 else None
    if keep:
        return _sized_capacity(cap.cells_per_axis, x, h, box, cap.support, cap.skin,
                               capacity_multiplier, minimum=cap, quantile=quantile,
                               coarse_cells_per_axis=cap.coarse_cells_per_axis)
    return size(x, h, box, support=cap.support, skin=cap.skin,
                capacity_multiplier=capacity_multiplier, quantile=quantile)


# --------------------------------------------------------------------------------------
# reference


@functools.partial(jax.jit, static_argnums=0)
def _brute_hits(factor, x, h, box):
    """(N, N) bool pair matrix of the criterion, same arithmetic as `build`."""
    xw = _wrap(x, box)
    radius2 = (factor * h) ** 2
    hits = _within(xw[:, None], xw[None, :], radius2[:, None], radius2[None, :], box)
    return hits & ~jnp.eye(x.shape[0], dtype=bool)


def brute_force(positions, smoothing_length, box: Box, *, support: float,
                skin: float = DEFAULT_SKIN) -> NeighbourList:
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
        overflow=_overflow_geometry(cap.cells_per_axis, box, max_radius),
        max_count=jnp.asarray(int(counts.max()) if n else 0, dtype=jnp.int32),
        max_occupancy=jnp.asarray(n, dtype=jnp.int32),
        max_candidates=jnp.asarray(n, dtype=jnp.int32),
        max_radius=max_radius,
        capacity=cap,
        tail_ids=jnp.zeros((0,), jnp.int32),
        tail_idx=jnp.zeros((0, 0), jnp.int32),
        max_tail_rows=jnp.asarray(0, jnp.int32),
        max_wide_rows=jnp.asarray(0, jnp.int32),
        max_wide_candidates=jnp.asarray(0, jnp.int32),
        max_coarse_candidates=jnp.asarray(0, jnp.int32),
        max_crowded_rows=jnp.asarray(0, jnp.int32),
        max_crowded_cells=jnp.asarray(0, jnp.int32),
        max_h_growth=jnp.zeros((), h.dtype),
        max_halo_shortfall=jnp.zeros((), h.dtype),
    )
