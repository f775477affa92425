"""Building initial states: lattices and `Particles` from primitive variables."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from . import _aot
from . import neighbours as _nb
from ._config import Config
from ._host import to_device
from ._state import Box, Particles
from .density import density_on_list, unconverged

__all__ = ["Headroom", "lattice", "make_particles", "solve_density"]


class Headroom(NamedTuple):
    """How far the run may take the neighbour statistics from the initial state before its
    list must be re-allocated (one recompile each time), for `make_particles`.

    Attributes:
        h_growth: the cells are this many times the largest search radius wide (1.25), so
            that h may grow that much (a rarefying flow) on the same grid.
        occupancy: cell and stencil capacities, this many times the occupancies counted
            now (1.5; a compressing flow needs more).
        tail: the tail rows (the few crowded particles) are this many times as wide as the
            counts now need (1).
        skin: the list's skin (its radius over the kernel support, minus 1), so that h may
            grow that much in one step (`jspmhd.neighbours.DEFAULT_SKIN`, 0.03).
        wide: the fraction of the particles whose h may outgrow the rest (0). Where > 0 the
            list is built on two grids from the start (`jspmhd.neighbours.size`'s
            ``wide_fraction``): fine cells for the h of now, a coarse grid ``h_growth``
            times the largest search radius wide for those that grow (a hot, rarefying
            bubble). Then the few growing particles do not make every particle search cells
            sized for their future h.

    A problem whose flow is known to rarefy or compress (Orszag-Tang, the blast wave, the
    shock tubes) sets its own (its ``headroom=None``), so that its default run compiles one
    step program instead of two or three; ``headroom=Headroom()`` gives such a problem the
    general default. A run that outgrows them re-allocates as before.
    """

    h_growth: float = 1.25
    occupancy: float = 1.5
    tail: float = 1.0
    skin: float = _nb.DEFAULT_SKIN
    wide: float = 0.0


#: The general default: what a problem that does not set its own gets.
DEFAULT_HEADROOM = Headroom()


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
# the first pass trusts the first guess more: a skin of 0.5 tests (1.5 / 1.3)^ndim times the
# pairs of 0.3 (2.25x in 3D), and the lattices' guesses are right to 1e-4 (the rotor's,
# from its two lattice spacings, to 1.3x); a pass whose h reaches the skin is followed by
# passes with the full skin, as before (the shock tubes: h grows 1.45x at the discontinuity
# in 1D, where the wide skin costs little)
_FIRST_SKIN = {1: 0.5, 2: 0.3, 3: 0.2}
# a setup's density pass runs once or twice: where its distance tests are few, it is
# compiled without LLVM's optimisations: it compiles 2.7x faster (Orszag-Tang 128^2: 0.94 ->
# 0.35 s) and runs 2.2x slower (45 -> 100 ms), ~0.5 s less per problem setup; a large pass
# (blast-wave-3d: 110592 particles) is compiled as usual (unoptimised it ran 9 s longer).
# Compile + run of the rotor's pass at levels 0 / 3: 17.3 M tests 0.87 / 1.13 s, 25.0 M
# 1.16 / 1.19 s, 34.9 M 1.37 / 1.16 s. Cold, the levels break even near 25 M tests, but a
# rerun loads either program from the cache and then the unoptimised one costs its slower
# run (the rotor's setup: 1.62 s cold and 0.92 s again at 25 M, 2.09 / 0.65 s at 2^24)
_SETUP_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}
_UNOPTIMISED_TESTS = 2**24
# the first pass's neighbour counts from this many particles, where counting all of them
# would need a compiled build (`jspmhd.neighbours.size`'s ``sampled_counts``)
_SAMPLED_COUNTS = 4096


def _density_pass_fn(capacity, x, m, h, config: Config, fields=None):
    nl = _nb.build(capacity, x, h, config.box)
    idx = nl.dense()
    _, _, dens = density_on_list(x, m, idx, h, config, skin=capacity.skin)
    # the run's neighbour counts at the solved h, on this (wider) list: exact where every
    # run radius lies inside the list's radius of its particle
    factor = capacity.support * (1.0 + _nb.DEFAULT_SKIN)
    counts = _nb.listed_counts(idx, x, dens.h, config.box, factor)
    covered = factor * dens.h * (1.0 + 1e-9) <= capacity.radius_factor * h
    thermo = None if fields is None else _thermodynamics(config, dens.rho, **fields)
    return dens, nl.overflow, unconverged(config, dens.info, nl.overflow), counts, covered, thermo


def _density_pass(capacity, x, m, h, config: Config, fields=None):
    """Neighbour list and h solve for ``capacity`` (compiled once per capacity and shapes;
    with ``_SETUP_COMPILER_OPTIONS`` up to ``_UNOPTIMISED_TESTS`` distance tests). Returns
    (DensityResult, overflow, unconverged, the neighbour counts (N,) at the run's search
    radii (support (1 + DEFAULT_SKIN) h), whether this list holds all of them (N,), and
    `_thermodynamics` at the solved density for ``fields`` (dict of its u, P, v, B), or
    None without them: in the same program, one compile less per setup)."""
    args = (capacity, x, m, h, config, fields)
    small = capacity.distance_tests(x.shape[0]) <= _UNOPTIMISED_TESTS
    fn, _ = _aot.compiled("setup-density", _density_pass_fn, args,
                          _SETUP_COMPILER_OPTIONS if small else None)
    return fn(*args)


def solve_density(x, m, h, config: Config, headroom: Headroom = DEFAULT_HEADROOM):
    """Solve h and rho for positions x (N, ndim), masses m (N,), initial guess h (N,).

    Host-side loop: re-sizes the neighbour buffers until the solve converges inside them.

    Returns: (h, rho, omega, capacity) with the neighbour capacity sized for the result,
    with ``headroom``.
    """
    h, rho, omega, capacity, _ = _solve_density(x, m, h, config, headroom)
    return h, rho, omega, capacity


def _solve_density(x, m, h, config: Config, headroom: Headroom, fields=None):
    """`solve_density`, and `_thermodynamics` of ``fields`` at the solved density (None
    without them)."""
    x, m, h = np.asarray(x), np.asarray(m), np.asarray(h)
    kernel, box = config.kernel, config.box
    cfg = config.replace(neighbours=None)
    for attempt in range(20):
        support = kernel.support * float(np.max(h))
        box.check_support(support * 1.1)
        # as wide as the box allows, up to _SETUP_SKIN (_FIRST_SKIN in the first pass)
        widest = _FIRST_SKIN.get(box.ndim, _SETUP_SKIN) if attempt == 0 else _SETUP_SKIN
        periodic = [float(L) for L, p in zip(np.asarray(box.size), box.periodic) if p]
        room = min(periodic) / (2.0 * support) - 1.0 if periodic else widest
        skin = float(np.clip(0.9 * room, 0.1, widest))
        # a wide skin: h may double in one pass (a first guess far from the solution
        # converges in one or two passes instead of creeping up by the run's skin)
        # (one width of candidate rows: crowded rows are compiled code of their own, which
        # one build does not repay; the rotor's pass compiled 0.4-0.6 s longer with them)
        # (the first pass's row width from a sample's counts where counting all would
        # compile a build of its own: the 3D blast wave's sizing compiled ~1 s; the pass
        # reports an overflow if the sample missed the largest count, and the next pass is
        # sized on exact counts)
        capacity = _nb.size(x, h, box, support=kernel.support, skin=skin, quantile=None,
                            crowded=False,
                            sampled_counts=_SAMPLED_COUNTS if attempt == 0 else None)
        dens, overflow, failed, counts, covered, thermo = _density_pass(capacity, x, m, h, cfg,
                                                                        fields)
        h = np.asarray(dens.h)
        info = np.asarray(dens.info)
        if info[2] == 0.0 and not bool(overflow):
            break
    else:
        raise RuntimeError("density: the smoothing length did not converge in the setup")
    if bool(failed):
        raise RuntimeError("density: the smoothing length did not converge in the setup "
                           f"(last relative change {float(info[1]):.2e})")
    # headroom for an evolving flow (by default cells 25% wider than the search radius: h
    # may grow that much before the grid must be rebuilt; 1.5x the counted neighbours)
    # (the neighbour counts from the pass: counting them again on the host took 0.1 s in
    # 2D and 1.4 s for the 3D blast wave, with a compiled count; the rows whose run radius
    # reaches past this list's, -1, are counted on the host: the rotor's disc edge, where
    # the solved h outgrew the first guess's skin, instead of all, 0.14 s)
    capacity = _nb.size(x, h, box, support=kernel.support, cell_margin=headroom.h_growth,
                        occupancy_multiplier=headroom.occupancy, tail_multiplier=headroom.tail,
                        skin=headroom.skin, wide_fraction=headroom.wide,
                        neighbour_counts=np.where(np.asarray(covered), np.asarray(counts),
                                                  -1))
    return dens.h, dens.rho, dens.omega, capacity, thermo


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
    headroom: Headroom = DEFAULT_HEADROOM,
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
        headroom: how far the flow may take h and the cell occupancies before the
            neighbour list is re-allocated (`Headroom`; the general default).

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
        volume = float(np.prod(np.asarray(config.box.upper) - np.asarray(config.box.lower)))
        mean_rho = float(np.sum(m)) / volume
        h = float(config.hfact) * (m / mean_rho) ** (1.0 / ndim)
    if (u is None) == (P is None):
        raise ValueError("make_particles: give exactly one of u and P")
    u = None if u is None else np.broadcast_to(np.asarray(u, dtype=float), (n,))
    P = None if P is None else np.broadcast_to(np.asarray(P, dtype=float), (n,))
    fixed = np.zeros((n,), bool) if fixed is None else np.asarray(fixed, bool)
    # (np.ascontiguousarray: a broadcast view would be expanded by a compiled broadcast)
    arrays = {k: to_device(np.ascontiguousarray(a))
              for k, a in dict(x=x, v=v, m=m, B=B, u=u, P=P, fixed=fixed).items()
              if a is not None}
    fields = dict(u=arrays.pop("u", None), P=arrays.pop("P", None), v=arrays["v"],
                  B=arrays.pop("B"))
    # the thermodynamics at the solved density come from the density pass's program
    h, rho, _, capacity, thermo = _solve_density(x, m, np.asarray(h, float), config,
                                                 headroom, fields)
    arrays.update(thermo)
    particles = Particles(**arrays, h=to_device(h), rho=to_device(rho),
                          energy_variable=config.energy_variable)
    return particles, config.replace(neighbours=capacity)


def _thermodynamics(config: Config, rho, u, P, v, B) -> dict:
    """u (from P where u is None), the energy variable, P, B/rho and the switches' initial
    values of N particles (traced into the setup's density pass: eagerly, each operation
    was compiled on its own, a dozen compiles, ~0.15 s of a setup)."""
    n = rho.shape[0]
    if u is None:
        u = config.eos.internal_energy(rho, P)
    if config.energy_variable == "total":
        energy = u + 0.5 * jnp.sum(v**2, axis=-1) + 0.5 * jnp.sum(B**2, axis=-1) / rho
    else:
        energy = u
    return dict(Brho=B / rho[:, None], energy=energy, pressure=config.eos.pressure(rho, u),
                alpha=config.viscosity.initial(n), alpha_B=config.resistivity.initial(n),
                alpha_u=config.conductivity.initial(n))
