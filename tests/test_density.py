"""Density summation, the h solve and its implicit derivatives."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_state

import jspmhd
from jspmhd._pairs import gather, pair_geometry
from jspmhd.density import density
from jspmhd.integrate import Leapfrog, drift, kick, predict_smoothing_length


@pytest.mark.parametrize("ndim,n1", [(1, 50), (2, 20), (3, 8)])
@pytest.mark.parametrize("kernel", ["cubic", "quintic", "wendland-c4"])
def test_uniform_lattice_density(ndim, n1, kernel):
    kern = jspmhd.kernels.get_kernel(kernel)
    box = jspmhd.Box([0.0] * ndim, [1.0] * ndim, periodic=True)
    cfg = jspmhd.Config(box=box, kernel=kern, hfact=kern.default_hfact)
    x = jspmhd.lattice(box, n1)
    n = len(x)
    m = 2.5 / n
    p, cfg = jspmhd.make_particles(cfg, x, m, P=1.0)
    rho = np.asarray(p.rho)
    # uniform to round-off, and equal to the direct lattice sum at the solved h
    assert np.max(np.abs(rho / rho[0] - 1)) < 1e-10
    h = float(p.h[0])
    d = x - x[0]
    d = d - np.round(d)
    r = np.linalg.norm(d, axis=1)
    direct = m * float(np.sum(kern.value(jnp.asarray(r), h, ndim)))
    assert abs(direct / rho[0] - 1) < 1e-10
    # the lattice density itself (the continuum value) to the kernel's discretisation error;
    # Wendland kernels carry a known positive density bias (Dehnen & Aly 2012)
    bias = 1e-2 if kernel == "wendland-c4" else 2e-3
    assert abs(rho[0] / 2.5 - 1) < bias
    # h = hfact (m/rho)^(1/ndim) to the tolerance
    rel = np.abs(np.asarray(p.h) / (kern.default_hfact * (m / rho) ** (1 / ndim)) - 1)
    assert rel.max() < 1e-8


@pytest.mark.parametrize("ndim", [1, 2, 3])
def test_h_rho_consistent_disordered(ndim):
    p, cfg = random_state(ndim, seed=3, n_per_axis={1: 64, 2: 12, 3: 8}[ndim])
    d = jspmhd.derivatives(p, cfg)
    rel = np.abs(np.asarray(d.h) / (1.2 * (np.asarray(p.m) / np.asarray(d.rho)) ** (1 / ndim)) - 1)
    assert rel.max() < 1e-8
    assert float(d.density_info[0]) <= 4  # already converged state: Newton stops at once


def _density_of_positions(p, cfg):
    nl = jspmhd.neighbours.build(cfg.neighbours, p.x, p.h, cfg.box)

    def rho_of(x):
        pairs = pair_geometry(x, nl.dense(), cfg.box)
        m_b = jnp.where(pairs.mask, gather(p.m, nl.dense()), 0.0)
        return density(cfg.kernel, p.ndim, pairs.r, p.m, m_b, cfg.hfact, p.h,
                       p.h * (1 + cfg.neighbours.skin), tolerance=1e-13,
                       max_iterations=50).rho

    return rho_of


@pytest.mark.parametrize("ndim", [1, 2])
def test_implicit_derivative_matches_finite_difference(ndim):
    p, cfg = random_state(ndim, seed=4)
    rho_of = _density_of_positions(p, cfg)
    rng = np.random.default_rng(0)
    dx = jnp.asarray(rng.normal(size=p.x.shape))
    _, jvp = jax.jvp(rho_of, (p.x,), (dx,))
    eps = 1e-6
    fd = (rho_of(p.x + eps * dx) - rho_of(p.x - eps * dx)) / (2 * eps)
    np.testing.assert_allclose(jvp, fd, rtol=1e-6, atol=1e-9 * float(jnp.max(jnp.abs(fd))))
    # reverse mode through the same solve
    g = jax.grad(lambda x: jnp.sum(rho_of(x) ** 2))(p.x)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(jnp.sum(g * dx), jnp.sum(2 * rho_of(p.x) * jvp), rtol=1e-10)


def test_density_rate_matches_jvp_of_density():
    """d rho/dt of the hand-coded continuity equation = jvp of the density sum along v."""
    p, cfg = random_state(2, seed=5)
    rho_of = _density_of_positions(p, cfg)
    _, jvp = jax.jvp(rho_of, (p.x,), (p.v[:, :2],))
    d = jspmhd.derivatives(p, cfg)
    np.testing.assert_allclose(d.drhodt, jvp, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(jvp))))


def test_nonconvergence_is_an_error():
    p, cfg = random_state(1, seed=6)
    cfg = cfg.replace(max_density_iterations=1, density_tolerance=1e-14)
    # a state whose h is 1% from the solution (inside the skin) cannot converge to 1e-14 in
    # one step
    p = _with_h(p, p.h * 0.99)
    with pytest.raises(Exception, match="did not converge"):
        jspmhd.derivatives(p, cfg)


def _with_h(p, h):
    return jspmhd.Particles(**{**{k: getattr(p, k) for k in (
        "x", "v", "m", "Brho", "energy", "rho", "pressure", "fixed", "alpha", "alpha_B",
        "alpha_u")}, "h": h, "energy_variable": p.energy_variable})


def test_h_beyond_the_skin_is_an_overflow():
    """h that must grow by more than 1 + skin is not clamped silently: the list overflows
    and reports the growth it stopped at."""
    p, cfg = random_state(1, seed=6)
    skin = cfg.neighbours.skin
    ok = jspmhd.derivatives(_with_h(p, p.h / (1 + 0.5 * skin)), cfg)  # within reach
    assert not bool(ok.overflow)
    np.testing.assert_allclose(ok.h, jspmhd.derivatives(p, cfg).h, rtol=1e-7)
    far = jspmhd.derivatives(_with_h(p, p.h * 0.8), cfg.replace(checks="off"))
    assert bool(far.overflow)
    assert float(far.neighbours.max_h_growth) >= skin * (1 - 1e-9)


def test_float32_state_converges_with_a_dtype_tolerance():
    """A state cast to float32 keeps density_tolerance = 1e-8 in its config, below float32
    round-off: the solve must stop at the float32 tolerance instead of failing."""
    p, cfg = jspmhd.problems.orszag_tang(resolution=16)
    p32, cfg32 = jspmhd.astype((p, cfg), jnp.float32)
    assert cfg32.density_tolerance == 1e-8
    d64 = jspmhd.derivatives(p, cfg)
    d32 = jspmhd.derivatives(p32, cfg32)  # raises if the h iteration did not converge
    assert d32.h.dtype == jnp.float32
    assert float(d32.density_info[1]) <= jspmhd.density.tolerance_for(1e-8, jnp.float32)
    np.testing.assert_allclose(np.asarray(d32.h), np.asarray(d64.h), rtol=3e-5)
    np.testing.assert_allclose(np.asarray(d32.dvdt), np.asarray(d64.dvdt), rtol=0,
                               atol=1e-4 * float(jnp.max(jnp.abs(d64.dvdt))))



def test_stopping_rule_bounds_the_error_left():
    """The solve stops when Newton's quadratic convergence bounds the error left below the
    tolerance: its h equals a solve run to round-off within the bound it reports, from a
    first guess 2% off, from the previous h and from the leapfrog's predicted guess; and the
    predicted guess needs fewer iterations than the previous h."""
    p, cfg = jspmhd.problems.orszag_tang(resolution=16)
    state = jspmhd.simulate(p, cfg, 0.05, n_steps=6).particles
    state, rates, _ = Leapfrog().init(state, cfg)
    dt = rates.dt
    moved = drift(kick(state, rates, 0.5 * dt), state.v, dt, cfg)
    predicted = predict_smoothing_length(moved, rates, dt).h
    strict = cfg.replace(density_tolerance=1e-15, max_density_iterations=30)
    exact = jspmhd.derivatives(moved, strict).h
    iterations = []
    for guess in (moved.h * 1.02, moved.h, predicted):
        d = jspmhd.derivatives(dataclasses.replace(moved, h=guess), cfg)
        bound = float(d.density_info[1])
        assert bound <= 1e-8
        err = float(jnp.max(jnp.abs(d.h / exact - 1)))
        assert err <= max(bound, 1e-14), (err, bound)
        iterations.append(int(d.density_info[0]))
    assert iterations[2] < iterations[1]


def test_run_widens_a_skin_that_h_outgrows(tmp_path):
    """A run whose h grows past 1 + skin of its prediction in one step re-allocates a wider
    skin and goes on: the result equals a run with a wide skin from the start."""
    p, cfg = jspmhd.problems.brio_wu(resolution=250)
    narrow = cfg.replace(neighbours=cfg.neighbours.replace(skin=1e-4))
    wide = cfg.replace(neighbours=cfg.neighbours.replace(skin=0.03))
    messages = []
    final, series = jspmhd.run(p, narrow, 0.004, out=tmp_path / "narrow.h5", progress=False,
                               log=messages.append)
    ref, ref_series = jspmhd.run(p, wide, 0.004, out=tmp_path / "wide.h5", progress=False,
                                 log=None)
    assert any("re-allocated" in m for m in messages)
    assert len(series["time"]) == len(ref_series["time"])
    # the same pairs summed in another order (the lists differ in their skin pairs, which
    # add zeros): equal to the round-off accumulated over the run's steps
    np.testing.assert_allclose(final.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(final.energy, ref.energy, rtol=1e-10)


def test_setup_sized_from_a_sample_that_misses_the_crowded_rows_sizes_again(monkeypatch):
    """The setup's first neighbour list is sized from a sample's counts where counting every
    particle would compile a build: a sample of the emptiest stencils (it misses the clump's
    large counts) makes that list overflow, and the next pass, sized on exact counts, ends
    at the solution of the exactly sized setup (both within the solve's tolerance of it) and
    sizes the run's list the same."""
    from jspmhd import neighbours as nb
    from jspmhd import setup

    rng = np.random.default_rng(5)
    box = jspmhd.Box([0.0, 0.0], [1.0, 1.0], periodic=True)
    cfg = jspmhd.Config(box=box)
    # a jittered lattice compressed toward x = 0 and y = 0 (density contrast ~3 per axis)
    grid = jspmhd.lattice(box, 28)
    u = (grid + 0.2 / 28 * rng.standard_normal(grid.shape)) % 1
    x = (u - 0.5 * np.sin(2 * np.pi * u) / (2 * np.pi)) % 1
    m = np.full(len(x), 1.0 / len(x))
    h0 = np.full(len(x), 1.2 / 28)
    exact = setup.solve_density(x, m, h0, cfg)

    monkeypatch.setattr(nb, "_COMPILED_COUNT_PAIRS", 0)

    def emptiest(h, stencil_occupancy, sample):
        rows = np.zeros(h.shape[0], bool)
        rows[np.argsort(stencil_occupancy, kind="stable")[:sample]] = True
        return rows

    overflowed = []
    original = setup._density_pass

    def spied(capacity, *args):
        out = original(capacity, *args)
        overflowed.append(bool(out[1]))
        return out

    monkeypatch.setattr(nb, "_sample_rows", emptiest)
    monkeypatch.setattr(setup, "_SAMPLED_COUNTS", 64)
    monkeypatch.setattr(setup, "_density_pass", spied)
    sampled = setup.solve_density(x, m, h0, cfg)
    assert overflowed[0] and not overflowed[-1]
    tolerance = cfg.density_tolerance
    np.testing.assert_allclose(np.asarray(sampled[0]), np.asarray(exact[0]), rtol=tolerance)
    np.testing.assert_allclose(np.asarray(sampled[1]), np.asarray(exact[1]), rtol=tolerance)
    assert sampled[3] == exact[3]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_setup_of_uniformly_random_particles_converges_to_the_summation_density(seed):
    """Uniformly random positions (Poisson clumps: a particle with three close neighbours
    has its root at a small h, where f' >= 0 on the way): the h solve converges, and h and
    rho satisfy rho = m (hfact/h)^nu and the density summation (eq. 12, brute force over
    all pairs) to round-off. Growing h wherever f' >= 0 left these cycling."""
    rng = np.random.default_rng(seed)
    n = 800
    box = jspmhd.Box([0.0, 0.0], [1.0, 1.0], periodic=True)
    cfg = jspmhd.Config(box=box)
    x = rng.random((n, 2))
    p, cfg = jspmhd.make_particles(cfg, x, 1.0 / n, P=1.0)
    h, rho = np.asarray(p.h), np.asarray(p.rho)
    np.testing.assert_allclose(rho, (1.0 / n) * (float(cfg.hfact) / h) ** 2, rtol=1e-10)
    d = x[:, None, :] - x[None, :, :]
    d -= np.round(d)
    r = np.sqrt(np.sum(d * d, axis=-1))
    direct = (1.0 / n) * np.sum(np.asarray(cfg.kernel.value(jnp.asarray(r), jnp.asarray(h)[:, None],
                                                            2)), axis=1)
    np.testing.assert_allclose(rho, direct, rtol=1e-10)
