"""The circularly polarised Alfven wave (Toth 2000) in 1D, 2D and 3D, with its exact solution.

A circularly polarised Alfven wave is an exact nonlinear solution of ideal MHD at any
amplitude: the transverse field has constant magnitude, so the total pressure is uniform and
the wave travels without steepening at v_A = B_par / sqrt(rho). Setup (Toth 2000, sec. 6.1;
Gardiner & Stone 2005, sec. 5.2; 2008, sec. 5.2): rho = 1, P = 0.1, gamma = 5/3, B_par = 1,
wavelength 1, and with the phase phi = 2 pi (s - v_par t - sigma v_A t), s = k_hat . x,

    B = B_par k_hat + A (sin phi e1 + cos phi e2),
    v = v_par k_hat - sigma A / sqrt(rho) (sin phi e1 + cos phi e2),

A = 0.1, sigma = `direction` (+1: travelling along +k_hat, v_perp = -B_perp / sqrt(rho)),
(k_hat, e1, e2) a right-handed orthonormal triad. The exact solution at time t is the initial
state advected by (v_par + sigma v_A) t along k_hat; one period is 1 for the defaults
(``v_par = 1, direction = -1`` gives Toth's standing wave, which does not move).

Geometry: the wave vector is normal to the box's diagonal (hyper)plane x/Lx + y/Ly (+ z/Lz)
= 1, which is a wave front, and the box holds one wavelength along every axis (periodic):

* 1D: box [0, 1), k_hat = x_hat;
* 2D: box [0, sqrt 5) x [0, sqrt 5 / 2), k_hat = (1, 2) / sqrt 5 (the angle atan 2 = 63.4
  degrees of Gardiner & Stone 2005, whose 2:1 box is this one);
* 3D: box [0, 3) x [0, 1.5) x [0, 1.5), k_hat = (1, 2, 2) / 3 (sin alpha = 2/3,
  sin beta = 2 / sqrt 5 of Gardiner & Stone 2008, their 3 x 1.5 x 1.5 box).

Particles sit on a cubic (square) lattice of spacing 1/`resolution` (rounded per axis to fit
the box, so that ``resolution`` counts lattice spacings per wavelength), with equal masses
scaled by 1/`lattice_density_factor` so that the solved SPH density is exactly rho.
"""

from __future__ import annotations

import math

import numpy as np

from .._config import Config
from .._state import Box
from ..setup import lattice, make_particles
from ._registry import default_config, register_problem
from .shock_tube import lattice_density_factor

__all__ = ["cp_alfven", "cp_alfven_exact", "cp_alfven_error", "cp_alfven_geometry",
           "cp_alfven_period"]

_S5 = math.sqrt(5.0)

# box lengths and the triad (k_hat, e1, e2) per number of dimensions (wavelength 1)
_GEOMETRY = {
    1: ((1.0,), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    2: ((_S5, _S5 / 2.0), (1.0 / _S5, 2.0 / _S5, 0.0), (-2.0 / _S5, 1.0 / _S5, 0.0),
        (0.0, 0.0, 1.0)),
    3: ((3.0, 1.5, 1.5), (1.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0), (-2.0 / _S5, 1.0 / _S5, 0.0),
        (-2.0 / (3.0 * _S5), -4.0 / (3.0 * _S5), 5.0 / (3.0 * _S5))),
}


def _check_ndim(ndim) -> int:
    if ndim not in (1, 2, 3):
        raise ValueError(f"ndim must be 1, 2 or 3, got {ndim}")
    return int(ndim)


def cp_alfven_geometry(ndim: int = 1, wavelength: float = 1.0):
    """Box lengths and the wave's orthonormal triad.

    Args:
        ndim: 1, 2 or 3.
        wavelength: the wavelength (the box scales with it).

    Returns:
        (lengths, k_hat, e1, e2): ``lengths`` (ndim,) the box edges (the box is
        [0, lengths)), ``k_hat`` (3,) the unit wave vector, ``e1``, ``e2`` (3,) the transverse
        unit vectors (k_hat x e1 = e2); vectors have 3 components, as v and B.
    """
    lengths, k, e1, e2 = _GEOMETRY[_check_ndim(ndim)]
    return (np.asarray(lengths) * float(wavelength), np.asarray(k), np.asarray(e1),
            np.asarray(e2))


def cp_alfven_period(*, rho0: float = 1.0, B_par: float = 1.0, v_par: float = 0.0,
                     direction: int = 1, wavelength: float = 1.0) -> float:
    """Time for the wave to travel one wavelength: wavelength / |v_par + direction v_A|,
    v_A = B_par / sqrt(rho0) (1 for the defaults). ValueError for a standing wave."""
    speed = v_par + direction * B_par / math.sqrt(rho0)
    if speed == 0.0:
        raise ValueError("cp_alfven_period: the wave does not move (v_par = -direction v_A)")
    return abs(wavelength / speed)


def cp_alfven_exact(x, t, *, ndim: int | None = None, amplitude: float = 0.1,
                    rho0: float = 1.0, B_par: float = 1.0, v_par: float = 0.0,
                    direction: int = 1, wavelength: float = 1.0):
    """The exact velocity and field of the wave at time ``t`` (the initial state advected).

    Args:
        x: positions (N, ndim) (any real coordinates; the solution is periodic).
        t: time.
        ndim: 1, 2 or 3 (default ``x.shape[1]``).
        amplitude, rho0, B_par, v_par, direction, wavelength: as in `cp_alfven`.

    Returns:
        (v, B): arrays (N, 3). Density and pressure are uniform (rho0 and the initial P).
    """
    x = np.asarray(x, dtype=float)
    ndim = x.shape[1] if ndim is None else _check_ndim(ndim)
    if x.ndim != 2 or x.shape[1] != ndim:
        raise ValueError(f"x: expected shape (N, {ndim}), got {x.shape}")
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction}")
    _, k, e1, e2 = cp_alfven_geometry(ndim)
    s = x @ k[:ndim]
    speed = v_par + direction * B_par / math.sqrt(rho0)
    phi = 2.0 * np.pi * (s - speed * float(t)) / wavelength
    perp = amplitude * (np.sin(phi)[:, None] * e1 + np.cos(phi)[:, None] * e2)
    B = B_par * k + perp
    v = v_par * k - direction / math.sqrt(rho0) * perp
    return v, B


def cp_alfven_error(particles, t, *, amplitude: float = 0.1, rho0: float = 1.0,
                    B_par: float = 1.0, v_par: float = 0.0, direction: int = 1,
                    wavelength: float = 1.0) -> dict[str, float]:
    """L1 errors of the transverse field and velocity against `cp_alfven_exact`.

    Args:
        particles: `Particles` of a `cp_alfven` run at time ``t`` (any ndim).
        t: their time.
        amplitude, rho0, B_par, v_par, direction, wavelength: the wave's parameters.

    Returns:
        dict with ``B_perp`` and ``v_perp``: the particle average of |P (q - q_exact)|,
        P the projection on the plane (e1, e2) (the Euclidean norm of both transverse
        components), q = B or v, evaluated at the particles' positions; and ``B_par``, the
        average |(B - B_exact) . k_hat|.
    """
    x = np.asarray(particles.x, dtype=float)
    ndim = x.shape[1]
    _, k, e1, e2 = cp_alfven_geometry(ndim)
    v_ex, B_ex = cp_alfven_exact(x, t, ndim=ndim, amplitude=amplitude, rho0=rho0,
                                 B_par=B_par, v_par=v_par, direction=direction,
                                 wavelength=wavelength)
    dB = np.asarray(particles.B, dtype=float) - B_ex
    dv = np.asarray(particles.v, dtype=float) - v_ex

    def perp(d):
        return float(np.mean(np.hypot(d @ e1, d @ e2)))

    return {"B_perp": perp(dB), "v_perp": perp(dv), "B_par": float(np.mean(np.abs(dB @ k)))}


@register_problem(
    "cp-alfven",
    description="circularly polarised Alfven wave (Toth 2000), 1D or along a box diagonal "
    "in 2D/3D (Gardiner & Stone 2005, 2008); exact: the initial state advected",
    t_end=1.0,
    ndim=None,
)
def cp_alfven(
    resolution: int = 32,
    *,
    ndim: int = 1,
    amplitude: float = 0.1,
    rho0: float = 1.0,
    P0: float = 0.1,
    B_par: float = 1.0,
    v_par: float = 0.0,
    direction: int = 1,
    gamma: float = 5.0 / 3.0,
    config: Config | None = None,
    **config_changes,
):
    """A circularly polarised Alfven wave of wavelength 1 in a periodic box (see the module
    doc for the fields and the geometry); one period (the default t_end) is
    `cp_alfven_period` = 1.

    Args:
        resolution: particles (lattice spacings) per wavelength, >= 8 (32). Particle
            numbers (the box volume times ``resolution``^ndim): 1D ``resolution``; 2D
            about 2.5 ``resolution``^2 (18 x 9 at 8); 3D 6.75 ``resolution``^3
            (24 x 12 x 12 = 3456 at 8, 96 x 48 x 48 = 221 184 at 32).
        ndim: 1, 2 or 3.
        amplitude: A, the magnitude of the transverse field (0.1).
        rho0, P0, B_par: background density, pressure and parallel field (1, 0.1, 1).
        v_par: background flow along k_hat (0).
        direction: +1 (the wave travels along +k_hat, v_perp = -B_perp / sqrt(rho)) or -1.
        gamma: adiabatic index (5/3).
        config: base `Config` (default: `MHD_DEFAULTS`, total energy); the box is replaced.
            The Borve correction is switched on unless ``config_changes`` say otherwise
            (as in `linear_wave`: without it the ideal equations are tensile-unstable at this
            beta = 0.2); pass ``config=Config(box=...).ideal()`` for the dissipation-free
            convergence runs.
        **config_changes: passed to ``Config.replace``.

    Returns: (particles, config).
    """
    ndim = _check_ndim(ndim)
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction}")
    if int(resolution) != resolution or resolution < 8:
        raise ValueError(f"resolution must be an integer >= 8 (particles per wavelength), got "
                         f"{resolution}")
    lengths, _, _, _ = cp_alfven_geometry(ndim)
    counts = tuple(max(int(round(L * resolution)), 1) for L in lengths)
    box = Box([0.0] * ndim, list(lengths), periodic=True)
    config_changes.setdefault("borve_correction", True)
    config = default_config(box, config, gamma=gamma, **config_changes)
    x = lattice(box, counts)
    n = x.shape[0]
    spacing = lengths / np.asarray(counts)
    m = rho0 * float(np.prod(lengths)) / n / lattice_density_factor(
        config.kernel, float(config.hfact), spacing)
    v, B = cp_alfven_exact(x, 0.0, ndim=ndim, amplitude=amplitude, rho0=rho0, B_par=B_par,
                           v_par=v_par, direction=direction)
    return make_particles(config, x, m, v=v, B=B, P=P0)
