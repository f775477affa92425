"""Tests of the cell-list neighbour lists (`jspmhd.neighbours`) against brute force."""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jspmhd  # noqa: F401  (float64)
from jspmhd import Box
from jspmhd import neighbours as nb

SUPPORT = 2.0


# --------------------------------------------------------------------------------------
# particle distributions in the unit box


def lattice(n_per_axis, ndim):
    g = (np.arange(n_per_axis) + 0.5) / n_per_axis
    x = np.stack(np.meshgrid(*([g] * ndim), indexing="ij"), axis=-1).reshape(-1, ndim)
    return x, np.full(len(x), 1.2 / n_per_axis)


def uniform(n, ndim, rng):
    """Uniform positions, h with a factor ~2 spread around 1.2 (V / N)^(1/ndim)."""
    x = rng.random((n, ndim))
    h = 1.2 * n ** (-1.0 / ndim) * np.exp(rng.uniform(-0.35, 0.35, n))
    return x, h


def clumped(n, ndim, rng):
    """A Gaussian clump (60 %) on a uniform background, h ~ (m / rho)^(1/ndim) from the
    distance to the ~(2^ndim * 3)-th nearest neighbour (computed by brute force)."""
    n_clump = int(0.6 * n)
    x = np.concatenate([
        np.clip(0.5 + 0.07 * rng.standard_normal((n_clump, ndim)), 0.0, 1.0 - 1e-9),
        rng.random((n - n_clump, ndim)),
    ])
    d = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))
    k = 3 * 2**ndim
    h = 0.5 * np.sort(d, axis=1)[:, k]
    return x, h


def disc(n, ndim, rng):
    """A lattice of n per axis with a central disc (ball) of radius 0.1 on a lattice
    sqrt(10) times finer, as the rotor's, jittered by 10% of the spacing; h = 1.2 x the
    local spacing."""
    outer, h_out = lattice(n, ndim)
    inner, h_in = lattice(int(np.sqrt(10.0) * n), ndim)
    keep_out = np.linalg.norm(outer - 0.5, axis=1) >= 0.1
    keep_in = np.linalg.norm(inner - 0.5, axis=1) < 0.1
    x = np.concatenate([outer[keep_out], inner[keep_in]])
    h = np.concatenate([h_out[keep_out], h_in[keep_in]])
    x = x + 0.1 * (h / 1.2)[:, None] * rng.uniform(-1, 1, x.shape)
    return np.clip(x, 0.0, 1.0 - 1e-9), h


def make_case(ndim, periodic, dist, n, seed):
    rng = np.random.default_rng(seed)
    if dist == "lattice":
        x, h = lattice(n, ndim)
    elif dist == "disc":
        x, h = disc(n, ndim, rng)
    elif dist == "uniform":
        x, h = uniform(n, ndim, rng)
    else:
        x, h = clumped(n, ndim, rng)
    periodic = tuple(periodic)
    # on open axes, push a few particles slightly out of the box (escaping particles)
    out = rng.random(len(x)) < 0.03
    for d, p in enumerate(periodic):
        if not p:
            x[out, d] = np.where(x[out, d] < 0.5, -0.02 * rng.random(out.sum()),
                                 1.0 + 0.03 * rng.random(out.sum()))
    box = Box(np.zeros(ndim), np.ones(ndim), periodic)
    return x, h, box


# --------------------------------------------------------------------------------------
# helpers


def row_sets(nlist):
    idx = np.asarray(nlist.dense())
    n = idx.shape[0]
    return [tuple(sorted(r[r < n].tolist())) for r in idx]


def assert_matches_brute_force(nlist, x, h, box):
    ref = nb.brute_force(x, h, box, support=nlist.capacity.support, skin=nlist.capacity.skin)
    assert not bool(nlist.overflow)
    got, want = row_sets(nlist), row_sets(ref)
    bad = [a for a in range(len(got)) if got[a] != want[a]]
    assert not bad, f"{len(bad)} rows differ, e.g. row {bad[0]}: {got[bad[0]]} vs {want[bad[0]]}"
    np.testing.assert_array_equal(np.asarray(nlist.count), np.asarray(ref.count))
    assert int(nlist.max_count) == int(ref.max_count)
    return ref


def assert_well_formed(nlist):
    assert nlist.idx.shape[1] == nlist.capacity.max_neighbours
    assert nlist.tail_idx.shape == (nlist.capacity.tail_rows, nlist.capacity.tail_neighbours)
    idx = np.asarray(nlist.dense())
    n, k = idx.shape
    assert idx.dtype == np.int32
    assert k == nlist.capacity.total_neighbours
    assert ((idx >= 0) & (idx <= n)).all()
    valid = idx < n
    # padding only at the end of each row, no self pairs, no duplicates
    count, k1 = np.asarray(nlist.count), nlist.capacity.max_neighbours
    has_tail = np.asarray(nlist.tail_slot()) < nlist.capacity.tail_rows
    held = np.minimum(count, k1) + has_tail * np.clip(count - k1, 0, k - k1)
    assert (valid.sum(1) == held).all()
    assert (valid == (np.arange(k)[None, :] < valid.sum(1)[:, None])).all()
    assert not (idx == np.arange(n)[:, None]).any()
    for row in idx:
        v = row[row < n]
        assert len(np.unique(v)) == len(v)


def assert_symmetric(nlist):
    rows = row_sets(nlist)
    pairs = {(a, b) for a, r in enumerate(rows) for b in r}
    assert all((b, a) in pairs for a, b in pairs)


def never_silently_wrong(nlist, x, h, box):
    """Overflow, or exactly brute force."""
    if not bool(nlist.overflow):
        assert_matches_brute_force(nlist, x, h, box)


# --------------------------------------------------------------------------------------
# equality with brute force


CASES = [
    (1, (True,), "uniform", 400),
    (1, (False,), "clumped", 400),
    (2, (True, True), "lattice", 24),
    (2, (False, False), "uniform", 800),
    (2, (True, False), "clumped", 1000),
    (2, (True, True), "clumped", 1000),
    (3, (True, True, True), "uniform", 1200),
    (3, (False, False, False), "clumped", 1200),
    (3, (True, False, True), "lattice", 12),
]


@pytest.mark.parametrize("ndim,periodic,dist,n", CASES)
def test_matches_brute_force(ndim, periodic, dist, n):
    x, h, box = make_case(ndim, periodic, dist, n, seed=ndim * 10 + len(dist))
    nl = nb.allocate(x, h, box, support=SUPPORT)
    assert_well_formed(nl)
    assert_matches_brute_force(nl, x, h, box)
    assert_symmetric(nl)
    assert int(nl.max_count) > 0
    # same capacity (no recompilation), moved particles and grown h: exact or flagged
    rng = np.random.default_rng(1)
    for growth, move in ((1.03, 0.2), (1.08, 0.5)):
        x2 = x + move * np.mean(h) * rng.uniform(-1, 1, x.shape)
        h2 = h * growth
        nl2 = nb.update(nl, x2, h2, box)
        assert_well_formed(nl2)
        never_silently_wrong(nl2, x2, h2, box)


@pytest.mark.parametrize("ndim,periodic,dist,n", [CASES[5], CASES[6], CASES[7]])
def test_compiled_sizing_counts_equal_the_numpy_ones(ndim, periodic, dist, n, monkeypatch):
    """Above `_COMPILED_COUNT_PAIRS` candidate pairs the sizing counts neighbours with the
    compiled build: the same occupancies and per-particle counts as numpy's exact count, and
    brute force's, so the capacity sized from them is the same."""
    x, h, box = make_case(ndim, periodic, dist, n, seed=ndim * 10 + len(dist))
    cells = nb.size(x, h, box, support=SUPPORT).cells_per_axis
    factor = SUPPORT * (1 + nb.DEFAULT_SKIN)
    numpy_counts = nb._host_counts(cells, x, h, box, factor)
    numpy_cap = nb.size(x, h, box, support=SUPPORT)
    monkeypatch.setattr(nb, "_COMPILED_COUNT_PAIRS", 0)
    compiled_counts = nb._host_counts(cells, x, h, box, factor)
    assert compiled_counts[:2] == numpy_counts[:2]
    np.testing.assert_array_equal(compiled_counts[2], numpy_counts[2])
    brute = nb.brute_force(x, h, box, support=SUPPORT)
    np.testing.assert_array_equal(compiled_counts[2], np.asarray(brute.count))
    assert nb.size(x, h, box, support=SUPPORT) == numpy_cap


@pytest.mark.parametrize("ndim,periodic,dist,n", [CASES[5], CASES[6]])
def test_sampled_sizing_counts_are_exact_on_their_rows(ndim, periodic, dist, n, monkeypatch):
    """Where counting every particle would compile a build, ``sample`` counts a few rows in
    numpy: brute force's counts on them (the largest h and the most crowded stencils among
    them), -1 on the others; `size` with ``sampled_counts`` at least N is the exact sizing,
    and on a lattice (every count the same) any sample sizes the list as the exact count."""
    x, h, box = make_case(ndim, periodic, dist, n, seed=ndim * 10 + len(dist))
    h = h * (1.0 + 0.5 * np.random.default_rng(3).random(n))  # spread h: a largest one
    cells = nb.size(x, h, box, support=SUPPORT).cells_per_axis
    factor = SUPPORT * (1 + nb.DEFAULT_SKIN)
    exact = nb.size(x, h, box, support=SUPPORT, quantile=None)
    monkeypatch.setattr(nb, "_COMPILED_COUNT_PAIRS", 0)
    occupancy, stencil_occupancy, counts = nb._host_counts(cells, x, h, box, factor,
                                                           sample=64)
    counted = counts >= 0
    assert 32 <= counted.sum() <= 64
    brute = np.asarray(nb.brute_force(x, h, box, support=SUPPORT).count)
    np.testing.assert_array_equal(counts[counted], brute[counted])
    assert counted[np.argmax(h)]
    _, cell_of, _, _, stencil_sums = nb._occupancies(cells, x, box)
    assert stencil_sums[cell_of[counted]].max() == stencil_occupancy
    assert (occupancy, stencil_occupancy) == nb._host_counts(cells, x, h, box, factor,
                                                             pairs=False)[:2]
    assert nb.size(x, h, box, support=SUPPORT, quantile=None, sampled_counts=n) == exact
    xl, hl = lattice(12, 3)
    lattice_box = Box(np.zeros(3), np.ones(3), (True, True, True))
    monkeypatch.setattr(nb, "_COMPILED_COUNT_PAIRS", 2**40)
    lattice_exact = nb.size(xl, hl, lattice_box, support=SUPPORT, quantile=None)
    monkeypatch.setattr(nb, "_COMPILED_COUNT_PAIRS", 0)
    assert nb.size(xl, hl, lattice_box, support=SUPPORT, quantile=None,
                   sampled_counts=16) == lattice_exact
    with pytest.raises(ValueError, match="sampled_counts"):
        nb.size(x, h, box, support=SUPPORT, sampled_counts=16)  # (the default quantile)


@pytest.mark.parametrize("ndim,periodic,dist,n", [CASES[0], CASES[5], CASES[7], CASES[8]])
def test_counts_on_a_wider_list_equal_the_sizing_counts(ndim, periodic, dist, n):
    """`listed_counts` on a list with a wider skin, at radii grown by up to that skin (as a
    setup's h solve leaves them), gives brute force's counts at those radii, and `size` fed
    with them the capacity that it counts by itself."""
    x, h, box = make_case(ndim, periodic, dist, n, seed=ndim * 10 + len(dist))
    wide = nb.allocate(x, h, box, support=SUPPORT, skin=0.3, quantile=None)
    rng = np.random.default_rng(5)
    grown = h * rng.uniform(0.8, 1.25, h.shape)  # 1.25 * 1.03 < 1.3
    counts = np.asarray(nb.listed_counts(wide.dense(), x, grown, box,
                                         SUPPORT * (1 + nb.DEFAULT_SKIN)))
    brute = nb.brute_force(x, grown, box, support=SUPPORT)
    np.testing.assert_array_equal(counts, np.asarray(brute.count))
    assert counts.max() > 0
    fed = nb.size(x, grown, box, support=SUPPORT, neighbour_counts=counts)
    assert fed == nb.size(x, grown, box, support=SUPPORT)
    # counts known for some particles only (-1 for the rest, counted by `size`), on one
    # grid and on two (whose counts come from the coarse grid)
    partial = np.where(rng.random(counts.shape) < 0.3, -1, counts)
    assert (partial < 0).any() and (partial >= 0).any()
    for fine_quantile in (None, 0.3):
        kwargs = dict(support=SUPPORT, fine_quantile=fine_quantile)
        if fine_quantile is not None:
            kwargs["wide_fraction"] = 0.05  # two grids wherever the fine grid is finer
        assert (nb.size(x, grown, box, neighbour_counts=partial, **kwargs)
                == nb.size(x, grown, box, **kwargs))


# --------------------------------------------------------------------------------------
# overflow


@pytest.fixture(scope="module")
def clump2d():
    x, h, box = make_case(2, (True, False), "clumped", 1000, seed=27)  # as in CASES
    return x, h, box, nb.allocate(x, h, box, support=SUPPORT)


def test_overflow_max_neighbours(clump2d):
    x, h, box, nl = clump2d
    cap = nl.capacity.replace(max_neighbours=int(nl.max_count) - 1, tail_rows=0)
    small = nb.build(cap, x, h, box)
    assert bool(small.overflow)
    assert int(small.max_count) == int(nl.max_count)  # the true count is still reported
    # the truncated rows hold a subset of the true neighbours
    full = row_sets(nl)
    assert all(set(r) <= set(f) for r, f in zip(row_sets(small), full))
    big = nb.reallocate(small, x, h, box)
    assert big.capacity.max_neighbours > cap.max_neighbours
    assert_matches_brute_force(big, x, h, box)


def test_tail_rows_hold_the_crowded_particles(clump2d):
    x, h, box, nl = clump2d
    cap = nl.capacity
    counts = np.asarray(nl.count)
    # the clump: rows sized for the typical count, the crowded rest in tail rows
    assert cap.tail_rows > 0 and cap.max_neighbours < counts.max()
    heavy = np.flatnonzero(counts > cap.max_neighbours)
    assert int(nl.max_tail_rows) == len(heavy) > 0
    ids = np.asarray(nl.tail_ids)
    np.testing.assert_array_equal(ids[: len(heavy)], heavy)
    assert (ids[len(heavy):] == len(x)).all()
    slot = np.asarray(nl.tail_slot())
    assert (slot[heavy] == np.arange(len(heavy))).all()
    assert (np.delete(slot, heavy) == cap.tail_rows).all()
    # fewer pair slots than one width for all
    wide = nb.allocate(x, h, box, support=SUPPORT, quantile=None).capacity
    assert wide.tail_rows == 0 and wide.max_neighbours >= counts.max()
    assert cap.max_neighbours * len(x) + cap.tail_rows * cap.tail_neighbours < \
        wide.max_neighbours * len(x)


def test_overflow_tail_rows(clump2d):
    x, h, box, nl = clump2d
    n_heavy = int(nl.max_tail_rows)
    small = nb.build(nl.capacity.replace(tail_rows=n_heavy - 1), x, h, box)
    assert bool(small.overflow)
    assert int(small.max_tail_rows) == n_heavy
    narrow = nb.build(nl.capacity.replace(
        tail_neighbours=int(nl.max_count) - nl.capacity.max_neighbours - 1), x, h, box)
    assert bool(narrow.overflow)
    for bad in (small, narrow):  # the rows held are true neighbours
        assert all(set(r) <= set(f) for r, f in zip(row_sets(bad), row_sets(nl)))
        big = nb.reallocate(bad, x, h, box)
        assert_matches_brute_force(big, x, h, box)


def test_overflow_cell_capacity(clump2d):
    x, h, box, nl = clump2d
    cap = nl.capacity.replace(cell_capacity=int(nl.max_occupancy) - 1)
    small = nb.build(cap, x, h, box)
    assert bool(small.overflow)
    big = nb.reallocate(small, x, h, box)
    assert big.capacity.cell_capacity >= int(nl.max_occupancy)
    assert_matches_brute_force(big, x, h, box)


def test_overflow_stencil_capacity(clump2d):
    x, h, box, nl = clump2d
    cap = nl.capacity.replace(stencil_capacity=int(nl.max_candidates) - 1)
    small = nb.build(cap, x, h, box)
    assert bool(small.overflow)
    assert_matches_brute_force(nb.reallocate(small, x, h, box), x, h, box)


def test_overflow_h_outgrows_cells(clump2d):
    x, h, box, nl = clump2d
    width = float(np.min(np.asarray(box.size) / np.asarray(nl.capacity.cells_per_axis)))
    radius = float(nl.max_radius)
    assert radius < width
    grown = h * (1.01 * width / radius)  # search radius now exceeds the cell width
    bad = nb.update(nl, x, grown, box)
    assert bool(bad.overflow)
    good = nb.reallocate(bad, x, grown, box)
    assert good.capacity.cells_per_axis != nl.capacity.cells_per_axis
    assert_matches_brute_force(good, x, grown, box)


def test_never_silently_wrong_random_stress():
    """Tight capacities and random perturbations: every list is flagged or exact."""
    x0, h0, box = make_case(2, (True, True), "uniform", 600, seed=7)
    nl = nb.allocate(x0, h0, box, support=SUPPORT, capacity_multiplier=1.0)
    rng = np.random.default_rng(8)
    flagged = 0
    for _ in range(6):
        x = x0 + 0.5 * np.mean(h0) * rng.uniform(-1, 1, x0.shape)
        h = h0 * rng.uniform(0.95, 1.1, len(h0))
        out = nb.update(nl, x, h, box)
        flagged += bool(out.overflow)
        never_silently_wrong(out, x, h, box)
    assert flagged > 0  # capacities sized exactly: some perturbations must overflow


def test_periodic_box_smaller_than_support():
    rng = np.random.default_rng(0)
    x = rng.random((50, 2))
    box = Box(np.zeros(2), np.ones(2), (True, False))
    h = np.full(50, 0.3)  # search radius 0.66 > L / 2 on the periodic axis
    nl = nb.allocate(x, h, box, support=SUPPORT)
    assert nl.capacity.cells_per_axis[0] == 1
    assert bool(nl.overflow)
    assert bool(nb.reallocate(nl, x, h, box).overflow)  # not curable by resizing
    assert bool(nb.brute_force(x, h, box, support=SUPPORT).overflow)
    # no such limit on an open axis
    assert not bool(nb.brute_force(x, h, Box(np.zeros(2), np.ones(2), False),
                                   support=SUPPORT).overflow)


# --------------------------------------------------------------------------------------
# transformations


@pytest.fixture(scope="module")
def lattice2d():
    x, h, box = make_case(2, (True, True), "lattice", 24, seed=0)
    return x, h, box, nb.allocate(x, h, box, support=SUPPORT)


def test_lattice_neighbour_count_2d(lattice2d):
    x, h, box, nl = lattice2d
    # search radius 2.64 dx: 20 lattice neighbours each
    assert (np.asarray(nl.count) == 20).all()
    # rows for the 95% quantile (20) plus 10%, rounded up to a multiple of 4; tail rows for
    # up to N/16 particles with up to 1.5 x 20 neighbours
    cap = nl.capacity
    assert (cap.max_neighbours, cap.tail_rows, cap.tail_neighbours) == (24, 40, 8)
    wide = nb.allocate(x, h, box, support=SUPPORT, quantile=None).capacity
    assert (wide.max_neighbours, wide.tail_rows) == (32, 0)  # 1.5 x 20 rounded up


def test_jit_and_vmap(lattice2d):
    x, h, box, nl = lattice2d
    rng = np.random.default_rng(6)
    x1 = x + 0.3 * np.mean(h) * rng.uniform(-1, 1, x.shape)
    jitted = jax.jit(nb.update)(nl, jnp.asarray(x1), jnp.asarray(h), box)
    assert row_sets(jitted) == row_sets(nb.update(nl, x1, h, box))
    never_silently_wrong(jitted, x1, h, box)
    xs = np.stack([x, x1])
    batched = jax.jit(jax.vmap(functools.partial(nb.build, nl.capacity),
                               in_axes=(0, None, None)))(xs, h, box)
    assert batched.idx.shape == (2,) + nl.idx.shape
    for i in range(2):
        one = jax.tree.map(lambda a, i=i: a[i], batched)
        never_silently_wrong(one, xs[i], h, box)
    assert not bool(batched.overflow[0])


def test_no_gradient_through_list(lattice2d):
    x, h, box, nl = lattice2d

    def loss(xx):
        out = nb.build(nl.capacity, xx, h, box)
        return jnp.sum(jnp.where(out.mask, 1.0, 0.0)) * jnp.sum(xx)

    g = jax.grad(loss)(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(g), 20.0 * len(x))


# --------------------------------------------------------------------------------------
# internals


@pytest.mark.parametrize("cells,periodic", [((5,), (True,)), ((4, 1), (False, True)),
                                            ((3, 4, 2), (True, False, False))])
def test_stencil_table_in_graph_matches_host(cells, periodic):
    host = nb._stencil(cells, periodic)
    graph = jax.jit(nb._stencil, static_argnums=(0, 1, 2))(cells, periodic, jnp)
    np.testing.assert_array_equal(host, np.asarray(graph))
    m = int(np.prod(cells))
    assert (host[:m, host.shape[1] // 2] == np.arange(m)).all()  # the centre is the cell
    assert (host[m] == m).all()
    for row in host[:m]:  # no cell twice
        real = row[row < m]
        assert len(np.unique(real)) == len(real)


@pytest.mark.parametrize("cells,periodic", [((5,), (True,)), ((3, 4), (True, False)),
                                            ((3, 4, 3), (True, True, False)),
                                            ((4, 1, 3), (True, True, True))])
def test_candidate_tables_hold_the_images_next_to_each_cell(cells, periodic):
    """Every candidate in a cell's stencil table is the periodic image of a particle (x + k L,
    k integer) within 1.5 cell widths of the cell's centre on the axes of 3 or more cells,
    and the particle itself on the other axes."""
    rng = np.random.default_rng(3)
    ndim = len(cells)
    box = Box(np.full(ndim, -0.5), np.full(ndim, 1.5), periodic)  # lower != 0, L = 2
    x = jnp.asarray(-0.5 + 2.0 * rng.random((400, ndim)))
    cell, order, _, count, start, _ = nb._sort_by_cell(cells, x, box)
    nbr = nb._stencil(cells, periodic)
    t = int(np.max(np.asarray(count)[nbr].sum(1)))
    cand, n_cand, _ = nb._stencil_contents(jnp.asarray(nbr), count, start, t, t, len(x))
    coords = [nb._append(x[:, d][order], jnp.inf) for d in range(ndim)]
    table = nb._candidate_coordinates(coords, cand, cells, box)
    m, width = int(np.prod(cells)), 2.0 / np.asarray(cells)
    centre = -0.5 + (np.stack(np.unravel_index(np.arange(m), cells), -1) + 0.5) * width
    real = np.arange(t)[None, :] < np.asarray(n_cand)[:m, None]
    for d in range(ndim):
        got, raw = np.asarray(table[d])[:m][real], np.asarray(coords[d][cand])[:m][real]
        k = (got - raw) / 2.0
        np.testing.assert_allclose(k, np.round(k), rtol=0, atol=1e-12)
        if periodic[d] and cells[d] >= 3:
            near = np.broadcast_to(centre[:, d : d + 1], real.shape)[real]
            assert (np.abs(got - near) <= 1.5 * width[d] + 1e-12).all()
            assert (np.round(k) != 0).any()  # some stencils wrap
        else:
            np.testing.assert_array_equal(got, raw)


@pytest.mark.parametrize("ndim,periodic", [(2, (True, True)), (2, (True, False)),
                                           (3, (True, True, True)), (3, (False, True, True))])
def test_pairs_across_periodic_faces_with_three_cells(ndim, periodic):
    """The tightest grid for the stencil's periodic images: 3 cells on the periodic axes
    (cells as wide as the search radius allows, so that the stencil spans the whole box),
    most particles within a search radius of the faces and corners, where pairs wrap: exactly
    brute force, also after a move and h growth with the same capacity."""
    rng = np.random.default_rng(7 + ndim)
    n = 400 if ndim == 2 else 500
    x = rng.random((n, ndim))
    near_face = rng.random(n) < 0.7
    x[near_face] = np.where(rng.random((near_face.sum(), ndim)) < 0.5,
                            0.12 * rng.random((near_face.sum(), ndim)),
                            1.0 - 0.12 * rng.random((near_face.sum(), ndim)))
    h = np.full(n, 0.32 / (SUPPORT * (1 + nb.DEFAULT_SKIN))) * rng.uniform(0.5, 1.0, n)
    box = Box(np.zeros(ndim), np.ones(ndim), periodic)
    nl = nb.allocate(x, h, box, support=SUPPORT)
    assert nl.capacity.cells_per_axis == (3,) * ndim
    assert_well_formed(nl)
    ref = assert_matches_brute_force(nl, x, h, box)
    assert_symmetric(nl)
    wrapping = [(a, b) for a, row in enumerate(row_sets(ref)) for b in row
                if np.any(np.abs(x[a] - x[b])[list(periodic)] > 0.5)]
    assert len(wrapping) > n  # the case tests pairs through the faces
    x2 = x + 0.02 * rng.uniform(-1, 1, x.shape)
    nl2 = nb.update(nl, x2, h * 1.02, box)
    never_silently_wrong(nl2, x2, h * 1.02, box)
    assert not bool(nl2.overflow)


def test_two_cells_on_a_periodic_axis_rejected():
    box = Box(np.zeros(2), np.ones(2), True)
    cap = nb.NeighbourCapacity(8, 8, (2, 3), SUPPORT)
    with pytest.raises(ValueError, match="periodic axis needs 1"):
        nb.build(cap, np.full((4, 2), 0.5), np.full(4, 0.1), box)


@contextlib.contextmanager
def x64_off(x, h):
    """JAX without 64-bit types for the block: yields x, h as float32 and the periodic
    unit box in float32."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        ndim = x.shape[1]
        yield (x.astype(np.float32), h.astype(np.float32),
               Box(np.zeros(ndim, np.float32), np.ones(ndim, np.float32), True))
    finally:
        jax.config.update("jax_enable_x64", previous)


def test_matches_brute_force_with_x64_off():
    """Without 64-bit types (``jspmhd run --dtype float32``) the hit words are 32-bit: a list
    with more than 32 candidates per particle must still be exact (uint64 words would be
    truncated to uint32 and lose hits silently)."""
    x, h, box = make_case(2, (True, True), "uniform", 1500, seed=5)
    with x64_off(x, h) as (x32, h32, box32):
        nl = nb.allocate(x32, h32, box32, support=SUPPORT)
        assert nl.capacity.candidates() > 64  # several words per particle
        got = row_sets(nl)
        ref = nb.brute_force(x32, h32, box32, support=SUPPORT)
        assert not bool(nl.overflow)
        assert got == row_sets(ref)


@pytest.mark.parametrize("unroll", [12, 0])
@pytest.mark.parametrize("ndim,periodic,dist,n", [CASES[4], CASES[7]])
def test_blocked_distance_test_equals_dense(ndim, periodic, dist, n, unroll, monkeypatch):
    """Where (particles x candidates) is large the build tests distances, and compacts rows
    of many hit words, in blocks of rows (bounded memory): forced here at a small size, it
    gives the dense build's list bitwise, and brute force's sets."""
    x, h, box = make_case(ndim, periodic, dist, n, seed=ndim * 10 + len(dist))
    nl = nb.allocate(x, h, box, support=SUPPORT)
    build_fresh = jax.jit(nb.build.__wrapped__, static_argnums=0)  # traced anew
    monkeypatch.setattr(nb, "_MAX_TEST_ENTRIES", 997)  # many blocks, the last one padded
    monkeypatch.setattr(nb, "_UNROLL_WORDS", unroll)  # 0: the searched (blocked) compaction
    blocked = build_fresh(nl.capacity, x, h, box)
    for name in ("idx", "count", "tail_ids", "tail_idx", "overflow", "max_count"):
        np.testing.assert_array_equal(np.asarray(getattr(blocked, name)),
                                      np.asarray(getattr(nl, name)), err_msg=name)
    assert_matches_brute_force(blocked, x, h, box)


# --------------------------------------------------------------------------------------
# two grids: fine cells for the typical h, a coarse grid for the few wide particles

TWO_GRID_CASES = [
    (1, (False,), "clumped", 400),
    (2, (True, True), "clumped", 1000),
    (2, (True, False), "clumped", 800),
    (3, (False, False, False), "clumped", 1500),
]


def two_grid_capacity(x, h, box, monkeypatch, fine_quantile=0.3):
    monkeypatch.setattr(nb, "_TWO_GRID_SAVING", 0)  # chosen wherever the fine grid is finer
    cap = nb.size(x, h, box, support=SUPPORT, fine_quantile=fine_quantile)
    assert cap.two_grids
    return cap


@pytest.mark.parametrize("blocked", [False, True])
@pytest.mark.parametrize("ndim,periodic,dist,n", TWO_GRID_CASES)
def test_two_grids_match_brute_force(ndim, periodic, dist, n, blocked, monkeypatch):
    """Two grids (wide particles left out of the fine cells, searched on the coarse grid)
    give exactly brute force's pairs, with tail rows, and in blocks of rows too."""
    x, h, box = make_case(ndim, periodic, dist, n, seed=ndim * 7 + n)
    cap = two_grid_capacity(x, h, box, monkeypatch)
    if blocked:
        monkeypatch.setattr(nb, "_MAX_TEST_ENTRIES", 997)
    nl = jax.jit(nb.build.__wrapped__, static_argnums=0)(cap, x, h, box)
    assert int(nl.max_wide_rows) > 0 and int(nl.max_wide_candidates) > 0
    assert_matches_brute_force(nl, x, h, box)


def test_two_grids_flag_every_buffer(monkeypatch):
    """Each two-grid buffer at the count found holds; one less overflows; h growing past
    the coarse cells overflows; `reallocate` cures the buffers and keeps the grids."""
    x, h, box = make_case(2, (True, True), "clumped", 1000, seed=3)
    cap = two_grid_capacity(x, h, box, monkeypatch)
    nl = nb.build(cap, x, h, box)
    exact = cap.replace(wide_rows=int(nl.max_wide_rows),
                        wide_candidates=int(nl.max_wide_candidates),
                        coarse_candidates=int(nl.max_coarse_candidates))
    assert not bool(nb.build(exact, x, h, box).overflow)
    for name in ("wide_rows", "wide_candidates", "coarse_candidates"):
        small = exact.replace(**{name: getattr(exact, name) - 1})
        bad = nb.build(small, x, h, box)
        assert bool(bad.overflow), name
        cured = nb.reallocate(bad, x, h, box)
        assert not bool(cured.overflow)
        assert cured.capacity.coarse_cells_per_axis == cap.coarse_cells_per_axis
        assert cured.capacity.cells_per_axis == cap.cells_per_axis
    widths = 1.0 / np.asarray(cap.coarse_cells_per_axis)
    grown = h * 1.01 * widths.min() / (cap.radius_factor * h.max())
    assert bool(nb.build(cap, x, grown, box).overflow)


def test_wide_fraction_two_grids_hold_a_growing_bubble():
    """``wide_fraction``: a uniform start (one grid otherwise) gets two grids, a coarse one
    ``cell_margin`` times the search radius wide and fine cells for the h of now, with room
    for that fraction of wide particles; when the h of a central bubble grows 3x the same
    capacity still holds the list exactly, where the one-grid list of the same start
    overflows (its cells are too narrow)."""
    box = Box([0.0, 0.0], [1.0, 1.0], periodic=True)
    x, h = lattice(60, 2)
    cap = nb.size(x, h, box, support=SUPPORT, cell_margin=3.5, wide_fraction=0.05)
    plain = nb.size(x, h, box, support=SUPPORT)
    assert cap.two_grids and not plain.two_grids
    assert cap.wide_rows >= 0.05 * x.shape[0] and cap.wide_candidates >= 0.025 * x.shape[0]
    widths = 1.0 / np.asarray(cap.coarse_cells_per_axis)
    assert widths.min() >= 3.5 * cap.radius_factor * h.max()
    assert np.prod(cap.cells_per_axis) >= 4 * np.prod(cap.coarse_cells_per_axis)
    r = np.linalg.norm(x - 0.5, axis=1)
    grown = np.where(r < 0.06, 3.0 * h, h)  # ~1.1% of the particles
    # rows as wide as the grown bubble's counts need (a real bubble rarefies as h grows, so
    # its counts stay; the rows are not what this tests)
    k = int(nb.brute_force(x, grown, box, support=SUPPORT).count.max())
    cap, plain = cap.replace(max_neighbours=k), plain.replace(max_neighbours=k)
    for hh in (h, grown):
        nl = nb.build(cap, x, hh, box)
        assert not bool(nl.overflow)
        assert_matches_brute_force(nl, x, hh, box)
    assert int(nb.build(cap, x, grown, box).max_wide_rows) > 0
    assert 1.0 / max(plain.cells_per_axis) <= plain.radius_factor * grown.max()
    assert bool(nb.build(plain, x, grown, box).overflow)
    with pytest.raises(ValueError, match="wide_fraction"):
        nb.size(x, h, box, support=SUPPORT, wide_fraction=1.5)


def test_sizing_headroom_for_occupancies_and_tail_rows():
    """`size`'s occupancy_multiplier sizes the cell and stencil capacities (not the rows),
    its tail_multiplier the tail rows' width: against the occupancies counted exactly."""
    rng = np.random.default_rng(3)
    box = Box([0.0, 0.0], [1.0, 1.0], periodic=True)
    x = rng.uniform(0.0, 1.0, (3000, 2))
    h = np.full(3000, 0.02) * rng.uniform(0.8, 1.6, 3000)  # a spread of counts: tail rows
    base = nb.size(x, h, box, support=2.0)
    grown = nb.size(x, h, box, support=2.0, occupancy_multiplier=3.0, tail_multiplier=2.0)
    assert base.tail_rows > 0 and grown.cells_per_axis == base.cells_per_axis
    occupancy, stencil_occupancy, _ = nb._host_counts(base.cells_per_axis, x, h, box,
                                                      base.radius_factor, pairs=False)
    assert grown.cell_capacity >= 3.0 * occupancy > base.cell_capacity
    assert grown.stencil_capacity >= min(3.0 * stencil_occupancy,
                                         grown.stencil_cells * grown.cell_capacity)
    assert grown.stencil_capacity > base.stencil_capacity
    assert grown.tail_neighbours >= 2 * base.tail_neighbours
    assert (grown.max_neighbours, grown.tail_rows) == (base.max_neighbours, base.tail_rows)
    with pytest.raises(ValueError, match="occupancy_multiplier"):
        nb.size(x, h, box, support=2.0, occupancy_multiplier=0.5)


def test_grid_fits_compares_the_searched_cells_with_the_radius():
    """`grid_fits`, the host's regrid decision (`reallocate` and the run driver): the radius
    times the margin must stay below the width of the cells searched (the coarse grid's where
    there are two) on every axis of more than one cell."""
    box = Box(np.zeros(2), np.array([1.0, 2.0]), (True, False))
    cap = nb.NeighbourCapacity(24, 8, (10, 1), support=2.0)  # cells 0.1 x 2.0
    assert nb.grid_fits(cap, box, 0.099)
    assert not nb.grid_fits(cap, box, 0.099, margin=1.02)  # 0.101 > 0.1
    assert not nb.grid_fits(cap, box, 0.1)  # a radius equal to the width does not fit
    assert nb.grid_fits(nb.NeighbourCapacity(24, 8, (1, 1), support=2.0), box, 5.0)
    # two grids: the fine cells (0.1 wide) are searched only for small h; the coarse ones
    # (0.25 x 0.5) decide
    two = nb.NeighbourCapacity(24, 8, (10, 4), support=2.0, coarse_cells_per_axis=(4, 4),
                               wide_rows=8, wide_candidates=8, coarse_candidates=8)
    assert nb.grid_fits(two, box, 0.2) and not nb.grid_fits(two, box, 0.25)
    assert not nb.grid_fits(two, box, 0.2, margin=1.3)  # 0.26 > 0.25


# --------------------------------------------------------------------------------------
# crowded rows (one grid, a dense region)


CROWDED_CASES = [
    (2, (False, False), "disc", 48),
    (2, (True, True), "disc", 48),
    (2, (True, False), "disc", 48),
]


def crowded_capacity(x, h, box, monkeypatch, **kwargs):
    monkeypatch.setattr(nb, "_CROWDED_SAVING", 0)  # chosen wherever they halve the work
    cap = nb.size(x, h, box, support=SUPPORT, fine_quantile=None, **kwargs)
    assert cap.crowded and not cap.two_grids
    return cap


def crowded_counts(cap, x, box):
    """(particles, occupied cells) whose stencil holds more than ``stencil_capacity``,
    counted in numpy."""
    _, cells = nb._wrap_and_bin(cap.cells_per_axis, x, box)
    m = int(np.prod(cap.cells_per_axis))
    counts = np.append(np.bincount(cells, minlength=m), 0)
    sums = counts[nb._stencil(cap.cells_per_axis, box.periodic)[:m]].sum(axis=1)
    return (int(np.sum(sums[cells] > cap.stencil_capacity)),
            int(np.sum((sums > cap.stencil_capacity) & (counts[:m] > 0))))


@pytest.mark.parametrize("blocked", [False, True])
@pytest.mark.parametrize("ndim,periodic,dist,n", CROWDED_CASES)
def test_crowded_rows_match_brute_force_and_the_one_width_list(ndim, periodic, dist, n,
                                                               blocked, monkeypatch):
    """Crowded rows (the particles of cells whose stencil holds more than the ordinary
    rows' candidates, searched on their own) give exactly brute force's pairs, with tail
    rows and in blocks of rows too, and the very rows, in the same order, of the list whose
    every row tests the most crowded stencil's candidates; with fewer distance tests."""
    x, h, box = make_case(ndim, periodic, dist, n, seed=ndim * 5 + n)
    cap = crowded_capacity(x, h, box, monkeypatch)
    one = cap.replace(stencil_capacity=cap.crowded_candidates, crowded_rows=0)
    n_particles = len(x)
    assert (cap.distance_tests(n_particles) < one.distance_tests(n_particles)
            == n_particles * cap.crowded_candidates)
    if blocked:
        monkeypatch.setattr(nb, "_MAX_TEST_ENTRIES", 997)
    nl = jax.jit(nb.build.__wrapped__, static_argnums=0)(cap, x, h, box)
    rows, cells = crowded_counts(cap, x, box)
    assert (int(nl.max_crowded_rows), int(nl.max_crowded_cells)) == (rows, cells)
    assert 0 < rows <= cap.crowded_rows and 0 < cells <= cap.crowded_cells
    assert_well_formed(nl)
    assert_matches_brute_force(nl, x, h, box)
    assert nl.capacity.tail_rows > 0 and int(nl.max_tail_rows) > 0
    ref = nb.build(one, x, h, box)
    for name in ("idx", "count", "tail_ids", "tail_idx", "max_count", "max_candidates"):
        np.testing.assert_array_equal(np.asarray(getattr(nl, name)),
                                      np.asarray(getattr(ref, name)), err_msg=name)


def test_crowded_rows_match_brute_force_with_x64_off(monkeypatch):
    """Crowded rows with 32-bit hit words (``jspmhd run --dtype float32``): exact."""
    x, h, box = make_case(2, (True, True), "disc", 48, seed=11)
    with x64_off(x, h) as (x32, h32, box32):
        cap = crowded_capacity(x32, h32, box32, monkeypatch)
        nl = nb.build(cap, x32, h32, box32)
        assert int(nl.max_crowded_rows) > 0 and not bool(nl.overflow)
        assert row_sets(nl) == row_sets(nb.brute_force(x32, h32, box32, support=SUPPORT))


def test_crowded_rows_flag_every_buffer(monkeypatch):
    """Each crowded buffer at the count found holds; one less overflows, the rows held are
    true neighbours, and `reallocate` cures it keeping the layout."""
    x, h, box = make_case(2, (True, True), "disc", 48, seed=3)
    cap = crowded_capacity(x, h, box, monkeypatch)
    nl = nb.build(cap, x, h, box)
    exact = cap.replace(crowded_rows=int(nl.max_crowded_rows),
                        crowded_cells=int(nl.max_crowded_cells),
                        crowded_candidates=int(nl.max_candidates))
    assert_matches_brute_force(nb.build(exact, x, h, box), x, h, box)
    full = row_sets(nl)
    for name in ("crowded_rows", "crowded_cells", "crowded_candidates"):
        bad = nb.build(exact.replace(**{name: getattr(exact, name) - 1}), x, h, box)
        assert bool(bad.overflow), name
        assert all(set(r) <= set(f) for r, f in zip(row_sets(bad), full)), name
        cured = nb.reallocate(bad, x, h, box)
        assert cured.capacity.crowded and cured.capacity.cells_per_axis == cap.cells_per_axis
        assert_matches_brute_force(cured, x, h, box)


def test_crowded_rows_where_a_dense_disc_would_widen_every_row():
    """`size` gives a lattice with a 10x denser disc (the rotor's layout) crowded rows at
    the default thresholds (they halve a build's work and save more than
    `_CROWDED_SAVING`), a uniform lattice none; a bad crowded capacity is a clear error."""
    box = Box([-0.5, -0.5], [0.5, 0.5], periodic=True)
    outer, _ = lattice(90, 2)
    outer = outer - 0.5
    inner, _ = lattice(285, 2)
    inner = inner - 0.5
    r_out, r_in = np.linalg.norm(outer, axis=1), np.linalg.norm(inner, axis=1)
    x = np.concatenate([outer[r_out >= 0.1], inner[r_in < 0.1]])
    h = np.where(np.linalg.norm(x, axis=1) < 0.1, 1.2 / 285, 1.2 / 90)
    cap = nb.size(x, h, box, support=SUPPORT)
    assert cap.crowded and not cap.two_grids
    assert cap.distance_tests(len(x)) < 0.6 * len(x) * cap.crowded_candidates
    nl = nb.build(cap, x, h, box)
    assert not bool(nl.overflow) and 0 < int(nl.max_crowded_rows) <= cap.crowded_rows
    assert not nb.size(outer, np.full(len(outer), 1.2 / 90), box, support=SUPPORT).crowded
    assert not nb.size(x, h, box, support=SUPPORT, crowded=False).crowded
    with pytest.raises(ValueError, match="crowded_candidates > stencil_capacity"):
        cap.replace(crowded_candidates=cap.stencil_capacity)
    with pytest.raises(ValueError, match="one grid"):
        nb.NeighbourCapacity(8, 8, (4, 4), SUPPORT, stencil_capacity=8, crowded_rows=8,
                             crowded_candidates=16, crowded_cells=4,
                             coarse_cells_per_axis=(2, 2), wide_rows=1, wide_candidates=1,
                             coarse_candidates=1)


def test_reallocation_grows_the_crowded_rows_from_the_list_statistics(monkeypatch):
    """A run's re-allocation (`jspmhd.simulation._grown_config`) after a crowded buffer
    overflowed keeps the grid and the layout and grows the crowded rows, cells and
    candidates past what the failed evaluation saw (times the multiplier)."""
    import types

    from jspmhd.simulation import _grown_config

    x, h, box = make_case(2, (True, True), "disc", 48, seed=3)
    cap = crowded_capacity(x, h, box, monkeypatch)
    nl = nb.build(cap, x, h, box)
    seen = {"max_crowded_rows": cap.crowded_rows + 40, "max_crowded_cells": cap.crowded_cells + 9,
            "max_candidates": cap.crowded_candidates + 24}
    stats = {k: jnp.asarray(getattr(nl, k)) for k in (
        "max_count", "max_occupancy", "max_tail_rows", "max_radius", "max_h_growth")}
    stats.update({k: jnp.asarray(v) for k, v in seen.items()})
    particles = types.SimpleNamespace(x=jnp.asarray(x), h=jnp.asarray(h))
    carry = types.SimpleNamespace(particles=particles, nb_stats=stats, t=jnp.asarray(0.1))
    config = jspmhd.Config(box=box).replace(neighbours=cap)
    _, new = _grown_config(config, carry, particles, 1.5)
    assert new.crowded and new.cells_per_axis == cap.cells_per_axis
    assert new.stencil_capacity >= cap.stencil_capacity
    assert new.crowded_rows >= 1.5 * seen["max_crowded_rows"]
    assert new.crowded_cells >= 1.5 * seen["max_crowded_cells"]
    assert new.crowded_candidates >= min(1.5 * seen["max_candidates"],
                                         new.stencil_cells * new.cell_capacity)
    assert_matches_brute_force(nb.build(new, x, h, box), x, h, box)


def test_a_run_that_outgrows_its_crowded_rows_reallocates_and_equals_one_width(
        monkeypatch):
    """A rotor run on crowded rows and cells one short of what its start needs
    re-allocates them (from the failed evaluation's list statistics) and goes on, with the
    very results of the run whose every row tests the most crowded stencil (the same lists,
    the same sums), step for step."""
    monkeypatch.setattr(nb, "_CROWDED_SAVING", 0)
    p, cfg = jspmhd.problems.rotor(resolution=60 * np.sqrt(10.0))  # 4612 particles
    cap = cfg.neighbours
    assert cap.crowded
    nl = nb.build(cap, p.x, p.h, cfg.box)
    tight = cap.replace(crowded_rows=int(nl.max_crowded_rows) - 1,
                        crowded_cells=int(nl.max_crowded_cells) - 1)
    one = cap.replace(stencil_capacity=cap.crowded_candidates, crowded_rows=0)
    messages = []
    final, series = jspmhd.run(p, cfg.replace(neighbours=tight), 0.004, progress=False,
                               log=messages.append)
    ref, ref_series = jspmhd.run(p, cfg.replace(neighbours=one), 0.004, progress=False,
                                 log=None)
    assert any("re-allocated" in m for m in messages), messages
    # (not the skin: the failed evaluation's h solve ran on truncated rows)
    assert "skin" not in messages[0] and "crowded rows" in messages[0]
    # the same lists; the two programs are compiled apart (the tests' unoptimised XLA
    # fuses their sums differently), so the same steps and states to the round-off of six
    # steps (the energy rates hold cancellations: 3e-9 relative between two valid lists
    # of this state); at XLA's default level bitwise (the default rotor run, 289 datasets)
    np.testing.assert_allclose(series["time"], ref_series["time"], rtol=1e-13, atol=0)
    for name in ("x", "v", "Brho", "energy", "h"):
        a, b = np.asarray(getattr(final, name)), np.asarray(getattr(ref, name))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.max(np.abs(b)),
                                   err_msg=name)
