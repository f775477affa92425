"""The adiabatic MHD blast wave (paper Fig. 2 in 2D; Balsara 1998), and its 3D version."""

from __future__ import annotations

import numpy as np

from .._config import Config
from .._state import Box
from ..setup import Headroom, lattice, make_particles
from ..switches import CullenDehnen
from ._registry import default_config, register_problem

__all__ = ["blast_wave", "blast_wave_3d"]

# the 2D blast's hot centre rarefies: its h grows ~4x by t = 0.02 (the default run
# re-allocated at steps 12 and 58 and ended on 9^2 cells of up to 248 particles, tail rows
# 22 wide, from 32^2 cells). Sized for that from the start, it compiles one step program
# instead of three (compile 17-21 -> 5-6 s). On two grids (``wide``): the few hundred
# particles of the bubble (352 at t = 0.02) are searched on the coarse 9^2 grid, the rest
# on 33^2 cells of the h of now, so that the build tests 200 + 304 candidates per particle
# instead of 2312 on one grid of 9^2 (step 83 -> 46 ms at t = 0.02)
HEADROOM_2D = Headroom(h_growth=4.2, occupancy=2.0, tail=3.0, wide=0.06)


@register_problem(
    "blast-wave",
    description="MHD blast wave, P = 1000 in r < 0.05, Bx = 10/sqrt(4 pi), 100^2 particles "
    "(paper Fig. 2); with --set ndim=3 a sphere r < 0.1 in a periodic cube of 48^3 (as "
    "blast-wave-3d)",
    t_end=0.02,
    ndim=None,
)
def blast_wave(
    resolution: int | None = None,
    *,
    radius: float | None = None,
    p_in: float = 1000.0,
    p_out: float = 1.0,
    rho0: float = 1.0,
    B0: float = 10.0 / np.sqrt(4.0 * np.pi),
    gamma: float = 1.4,
    smoothing: float = 0.0,
    ndim: int = 2,
    config: Config | None = None,
    headroom: Headroom | None = None,
    **config_changes,
):
    """Blast wave: rho = 1, P = ``p_in`` for r < ``radius`` and ``p_out`` outside, v = 0,
    B = (B0, 0, 0) with B0 = 10/sqrt(4 pi) (10 G in Gaussian units), gamma = 1.4, on a
    ``resolution``^2 square lattice in the periodic box [-0.5, 0.5]^2; t_end = 0.02.

    Args:
        resolution: particles per side (None: 100 in 2D, 48 in 3D).
        radius: radius of the over-pressured region (None: 0.05 in 2D, 0.1 in 3D).
        p_in, p_out, rho0, B0, gamma: the problem's parameters.
        smoothing: width (in particle spacings) of a tanh smoothing of the pressure jump
            (0: sharp, as in the paper).
        ndim: 2 (the paper's) or 3 (a sphere of radius ``radius`` in the periodic cube
            [-0.5, 0.5]^3, ``resolution``^3 particles: 48^3 = 110 592 by default, and the
            radius 0.1 holds about 500 of them, as the 2D radius 0.05 holds about 80 at
            100^2; ``jspmhd run blast-wave --set ndim=3`` is `blast_wave_3d`).
        config: base `Config` (default: `MHD_DEFAULTS` on the seed defaults, total energy
            equation, and the Cullen & Dehnen viscosity switch up to alpha = 2: at 100^2 it
            puts the density peak 0.70% / -0.73% from the grid solution's radius along /
            across the field, closest pair 0.29 h, total-energy error 2.5e-3, against
            +2.93% / +3.08%, 0.23 h and 3.2e-3 with the Morris & Monaghan switch; in 3D
            also ``borve_energy="conservative"``: the total energy is conserved to
            round-off, with the same peaks to 3 digits at 32^3);
        headroom: the neighbour list's room for the flow (`jspmhd.Headroom`; None: in 2D
            ``HEADROOM_2D``, sized for the default problem, in 3D the general `Headroom()`).
        **config_changes: passed to ``Config.replace``.

    Returns: (particles, config).
    """
    if ndim not in (2, 3):
        raise ValueError(f"ndim: the blast wave is set up in 2 or 3 dimensions, got {ndim}")
    if resolution is None:
        resolution = 100 if ndim == 2 else 48
    if resolution != int(resolution) or resolution < 1:
        raise ValueError(f"resolution: must be a positive integer, got {resolution}")
    resolution = int(resolution)
    if radius is None:
        radius = 0.05 if ndim == 2 else 0.1
    box = Box([-0.5] * ndim, [0.5] * ndim, periodic=True)
    if config is None:
        config_changes.setdefault("viscosity", CullenDehnen(alpha_min=0.0, alpha_max=2.0))
        if ndim == 3:
            # the Borve term's work taken from u: the total energy to round-off (32^3:
            # 4e-16 instead of 2.3e-4; 64^3: 1.04e-3 kept in e), the peaks and the shock's
            # roundness the same to 3 digits (in 2D it would move the peak along B from
            # +0.7% to +3.2% of the grid solution's radius, so 2D keeps the work in e)
            config_changes.setdefault("borve_energy", "conservative")
    config = default_config(box, config, gamma=gamma, **config_changes)
    x = lattice(box, resolution)
    n = x.shape[0]
    r = np.sqrt(np.sum(x**2, axis=-1))
    if smoothing > 0:
        w = 0.5 * (1.0 - np.tanh((r - radius) / (smoothing / resolution)))
    else:
        w = (r < radius).astype(float)
    P = p_out + (p_in - p_out) * w
    m = np.full(n, rho0 / n)
    B = np.zeros((n, 3))
    B[:, 0] = B0
    if headroom is None:
        headroom = HEADROOM_2D if ndim == 2 else Headroom()
    return make_particles(config, x, m, B=B, P=P, headroom=headroom)


@register_problem(
    "blast-wave-3d",
    description="3D MHD blast wave: the 2D problem's states in a sphere, periodic cube",
    t_end=0.02,
    ndim=3,
)
def blast_wave_3d(
    resolution: int = 48,
    *,
    radius: float = 0.1,
    p_in: float = 1000.0,
    p_out: float = 1.0,
    rho0: float = 1.0,
    B0: float = 10.0 / np.sqrt(4.0 * np.pi),
    gamma: float = 1.4,
    smoothing: float = 0.0,
    config: Config | None = None,
    **config_changes,
):
    """The 3D blast wave: `blast_wave` with ``ndim=3`` (``resolution``^3 particles, 48^3 =
    110 592 by default; the default radius 0.1 holds about 500 of them at that resolution, as
    the 2D radius 0.05 holds about 80 at 100^2)."""
    return blast_wave(resolution, radius=radius, p_in=p_in, p_out=p_out, rho0=rho0, B0=B0,
                      gamma=gamma, smoothing=smoothing, ndim=3, config=config,
                      **config_changes)
