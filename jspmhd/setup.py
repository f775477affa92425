"""Building initial states: lattices and `Particles` from primitive variables."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import _aot
from . import neighbours as _nb
from ._config import Config
from ._state import Box, Particles
from .density import density_on_list, unconverged

__all__ = ["lattice", "make_particles", "solve_density"]


def lattice(box: Box, n_per_axis, *, offset: float = 0.5) -> np.ndarray:
    """Cubic lattice filling the box: positions (prod(n_per_axis), ndim), cell-centred.

    Args: box; n_per_axis (int or one int per axis); offset in units of the spacing (0.5
    centres the points in their cells).
    """
    ndim = box.ndim
    n = np.broadcast_to(np.asarray(n_per_axis, dtype=int), (ndim,))
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    axes = [lo[d] + (np.arange(n[d]) + offset) * (hi[d] - lo[d]) / n[d] for d in range(ndim)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=-1)


_SETUP_SKIN = 0.5
# a setup's density pass runs once or twice: where its distance tests are few, it is
# compiled without LLVM's optimisations: it compiles 2.7x faster (Orszag-Tang 128^2: 0.94 ->
# 0.35 s) and runs 2.2x slower (45 -> 100 ms), ~0.5 s less per problem setup; a large pass
# (blast-wave-3d: 110592 particles) is compiled as usual (unoptimised it ran 9 s longer)
_SETUP_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}
_UNOPTIMISED_TESTS = 2**24


def _density_pass_fn(capacity, x, m, h, config: Config):
    nl = _nb.build(capacity, x, h, config.box)
    _, _, dens = density_on_list(x, m, nl.dense(), h, config, skin=capacity.skin)
    return dens, nl.overflow, unconverged(config, dens.info, nl.overflow)


def _density_pass(capacity, x, m, h, config: Config):
    """Neighbour list and h solve for ``capacity`` (compiled once per capacity and shapes;
    with ``_SETUP_COMPILER_OPTIONS`` up to ``_UNOPTIMISED_TESTS`` distance tests). Returns
    (DensityResult, overflow, unconverged)."""
    args = (capacity, x, m, h, config)
    small = x.shape[0] * capacity.candidates() <= _UNOPTIMISED_TESTS
    fn, _ = _aot.compiled("setup-density", _density_pass_fn, args,
                          _SETUP_COMPILER_OPTIONS if small else None)
    return fn(*args)


def solve_density(x, m, h, config: Config):
    """Solve h and rho for positions x (N, ndim), masses m (N,), initial guess h (N,).

    Host-side loop: re-sizes the neighbour buffers until the solve converges inside them.

    Returns: (h, rho, omega, capacity) with the neighbour capacity sized for the result.
    """
    x, m, h = np.asarray(x), np.asarray(m), np.asarray(h)
    kernel, box = config.kernel, config.box
    cfg = config.replace(neighbours=None)
    for _ in range(20):
        support = kernel.support * float(np.max(h))
        box.check_support(support * 1.1)
        # as wide as the box allows, up to _SETUP_SKIN
        periodic = [float(L) for L, p in zip(np.asarray(box.size), box.periodic) if p]
        room = min(periodic) / (2.0 * support) - 1.0 if periodic else _SETUP_SKIN
        skin = float(np.clip(0.9 * room, 0.1, _SETUP_SKIN))
        # a wide skin: h may double in one pass (a first guess far from the solution
        # converges in one or two passes instead of creeping up by the run's skin)
        capacity = _nb.size(x, h, box, support=kernel.support, skin=skin, quantile=None)
        dens, overflow, failed = _density_pass(capacity, x, m, h, cfg)
        h = np.asarray(dens.h)
        info = np.asarray(dens.info)
        if info[2] == 0.0 and not bool(overflow):
            break
    else:
        raise RuntimeError("density: the smoothing length did not converge in the setup")
    if bool(failed):
        raise RuntimeError("density: the smoothing length did not converge in the setup "
                           f"(last relative change {float(info[1]):.2e})")
    # headroom for an evolving flow: cells 25% wider than the search radius (h may grow
    # that much before the grid must be rebuilt) and 1.5x the counted neighbours
    capacity = _nb.size(x, h, box, support=kernel.support, cell_margin=1.25)
    return dens.h, dens.rho, dens.omega, capacity


def make_particles(
    config: Config,
    x,
    m,
    v=None,
    B=None,
    *,
    u=None,
    P=None,
    h=None,
    fixed=None,
) -> tuple[Particles, Config]:
    """Particles from primitive variables, with h and rho solved consistently.

    Args:
        config: the `Config` (box, eos, kernel, hfact, energy variable, switches).
        x: positions (N, ndim); m: masses (N,) or a scalar.
        v, B: velocity and magnetic field (N, 3) (zero if None); B/rho is formed with the
            solved density.
        u or P: specific internal energy, or pressure (converted at the solved density).
        h: initial guess of the smoothing length (N,); default from the mean density.
        fixed: boundary-particle mask (N,).

    Returns: (particles, config with ``neighbours`` sized for them).
    """
    # host arithmetic in numpy: eager jax.numpy would compile every operation
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != config.box.ndim:
        raise ValueError(f"x: expected shape (N, {config.box.ndim}), got {x.shape}")
    n, ndim = x.shape
    m = np.broadcast_to(np.asarray(m, dtype=float), (n,))
    v = np.zeros((n, 3)) if v is None else np.broadcast_to(np.asarray(v, float), (n, 3))
    B = np.zeros((n, 3)) if B is None else np.broadcast_to(np.asarray(B, float), (n, 3))
    if h is None:
        mean_rho = float(np.sum(m)) / float(config.box.volume)
        h = float(config.hfact) * (m / mean_rho) ** (1.0 / ndim)
    h, rho, _, capacity = solve_density(x, m, np.asarray(h, float), config)
    h, rho = np.asarray(h), np.asarray(rho)
    if (u is None) == (P is None):
        raise ValueError("make_particles: give exactly one of u and P")
    if u is None:
        u = config.eos.internal_energy(rho, np.broadcast_to(np.asarray(P, float), (n,)))
    u = np.broadcast_to(np.asarray(u, dtype=float), (n,))
    Brho = B / rho[:, None]
    if config.energy_variable == "total":
        energy = u + 0.5 * np.sum(v**2, axis=-1) + 0.5 * np.sum(B**2, axis=-1) / rho
    else:
        energy = u
    fixed = np.zeros((n,), bool) if fixed is None else np.asarray(fixed, bool)
    arrays = dict(x=x, v=v, m=m, Brho=Brho, energy=energy, h=h, rho=rho,
                  pressure=config.eos.pressure(rho, u), fixed=fixed)
    particles = Particles(
        **{k: jnp.asarray(a) for k, a in arrays.items()},
        alpha=config.viscosity.initial(n), alpha_B=config.resistivity.initial(n),
        alpha_u=config.conductivity.initial(n), energy_variable=config.energy_variable,
    )
    return particles, config.replace(neighbours=capacity)
