"""Travelling linear MHD waves (Stone et al. 2008 eigenvectors), 1D or oblique in 2D.

The density perturbation is carried by the particle spacing: equal-mass particles are moved
from a uniform lattice along the wave vector so that the cumulative mass follows
rho(s) = rho0 + A R_rho sin(2 pi s), s the phase coordinate (exact inverse of the cumulative
mass, not only to first order). The other fields are the eigenvector at the displaced
positions; the pressure follows the isentrope P0 (rho/rho0)^gamma of the *solved* SPH density
(``isentropic=True``), so that no entropy mode is excited by the O(h^2) difference between the
SPH and the intended density. The particle mass is scaled by 1/`lattice_density_factor` so
that the solved density of the unperturbed lattice is exactly rho0.

Stability: without dissipation (``Config.ideal()``) the engine's conservative SPMHD force is
unstable for this background (beta = 2 P0/B0^2 = 0.37): a static grid-scale mode (mostly vy, vz
and x, wavelength ~3.5 spacings) grows from round-off at a rate of about 0.5 N per unit time
(N particles per wavelength; both energy variables), so ideal runs over one period stay clean
only for N T <~ 35 (fast: N <= 64, Alfven: N <= 32, slow: N <= 16). ``borve_correction``
(subtract B (div B) from the force, Borve et al. 2001) is therefore switched on unless
``config_changes`` say otherwise; it removes the instability, and the errors then fall by
3.7-4.0 per doubling up to 256 particles per wavelength.
"""

from __future__ import annotations

import math

import numpy as np

from .._config import Config
from .._state import Box
from ..exact import linear_wave_eigenvector
from ..setup import lattice, make_particles
from ._registry import register_problem
from .shock_tube import lattice_density_factor

__all__ = ["linear_wave", "linear_wave_period", "LINEAR_WAVE_B0"]

LINEAR_WAVE_B0 = (1.0, math.sqrt(2.0), 0.5)


def linear_wave_period(kind: str = "fast", *, rho0: float = 1.0, P0: float | None = None,
                       B0=LINEAR_WAVE_B0, gamma: float = 5.0 / 3.0, v0: float = 0.0,
                       wavelength: float = 1.0) -> float:
    """Time for the wave to travel one wavelength: wavelength / |v0 + c| (fast 0.5, Alfven 1,
    slow 2 for the default background; entropy: wavelength / |v0|)."""
    P0 = 1.0 / gamma if P0 is None else P0
    speed, _ = linear_wave_eigenvector(kind, rho0, P0, B0, gamma, +1)
    lam = abs(v0 + speed)
    if lam == 0.0:
        raise ValueError("linear_wave_period: the wave does not move (entropy wave with v0 = 0)")
    return wavelength / lam


def _phase_of_mass(s0, rho0, a_rho):
    """s with rho0 s - (a_rho/2 pi)(cos 2 pi s - 1) = rho0 s0 (Newton; exact equal-mass
    spacing for rho = rho0 + a_rho sin 2 pi s)."""
    s = np.array(s0, dtype=float)
    for _ in range(50):
        f = rho0 * s - a_rho / (2 * np.pi) * (np.cos(2 * np.pi * s) - 1.0) - rho0 * s0
        df = rho0 + a_rho * np.sin(2 * np.pi * s)
        step = f / df
        s = s - step
        if np.max(np.abs(step)) < 1e-15:
            break
    return s


@register_problem(
    "linear-wave",
    description="travelling linear MHD wave (fast/slow/alfven/entropy), Stone et al. 2008 "
    "eigenvectors, 1D or oblique 2D",
    t_end=0.5,
    ndim=None,
)
def linear_wave(
    kind: str = "fast",
    *,
    ndim: int = 1,
    resolution: int = 64,
    amplitude: float = 1e-4,
    direction: int = 1,
    angle: float | None = None,
    rho0: float = 1.0,
    P0: float | None = None,
    B0=LINEAR_WAVE_B0,
    gamma: float = 5.0 / 3.0,
    v0: float | None = None,
    isentropic: bool = True,
    energy_variable: str | None = None,
    config: Config | None = None,
    **config_changes,
):
    """A travelling linear wave of wavelength 1 in a periodic box.

    Background rho0 = 1, P0 = 1/gamma, gamma = 5/3, B0 = (1, sqrt 2, 1/2) in the wave frame
    (parallel, perpendicular, z), at rest (entropy wave: v0 = 1); perturbation
    q = q0 + A R sin(2 pi s), s the coordinate along the wave vector. One period (t_end) is
    `linear_wave_period` (fast 0.5, Alfven 1, slow 2).

    Args:
        kind: "fast", "slow", "alfven" or "entropy".
        ndim: 1 (box [0, 1)) or 2 (box [0, 1/cos angle) x [0, 1/sin angle), so that one
            wavelength fits each side; ``angle = 0`` gives an 8-row strip).
        resolution: particles per wavelength (the lattice spacing is 1/resolution along each
            axis, rounded to fit the box).
        amplitude: A.
        direction: +1 (right-moving) or -1.
        angle: angle of the wave vector to the x axis in radians (2D; default atan(1/2)).
        rho0, P0, B0, gamma, v0: the background (P0 default 1/gamma; v0 default 0, 1 for
            the entropy wave; B0 and v0 are in the wave frame, B0[0] along the wave vector).
        isentropic: pressure from P0 (rho/rho0)^gamma at the solved density (else from the
            eigenvector at the particle position).
        energy_variable: "total" or "thermal" to override the one of ``config``.
        config: base `Config`; **config_changes: passed to ``Config.replace``
            (e.g. take ``config=Config(...).ideal()`` for the convergence runs).

    Returns: (particles, config). The wave vector is stored nowhere; use
        `linear_wave_period` for the period.
    """
    if ndim not in (1, 2):
        raise ValueError(f"ndim: must be 1 or 2, got {ndim}")
    if resolution < 8:
        raise ValueError(f"resolution: need at least 8 particles per wavelength, got "
                         f"{resolution}")
    P0 = 1.0 / gamma if P0 is None else float(P0)
    v0 = (1.0 if kind == "entropy" else 0.0) if v0 is None else float(v0)
    _, R = linear_wave_eigenvector(kind, rho0, P0, B0, gamma, direction)

    if ndim == 1:
        box = Box([0.0], [1.0], periodic=True)
        x0 = lattice(box, int(resolution))
        khat = np.array([1.0])
        that = None
    else:
        theta = math.atan2(1.0, 2.0) if angle is None else float(angle)
        c, s = math.cos(theta), math.sin(theta)
        if abs(c) < 1e-12:
            raise ValueError("angle: the wave vector must not be along y (use angle < pi/2)")
        Lx = 1.0 / abs(c)
        if abs(s) < 1e-12:
            ny = 8
            Ly = ny / float(resolution)
        else:
            Ly = 1.0 / abs(s)
            ny = max(int(round(resolution * Ly)), 8)
        nx = int(round(resolution * Lx))
        box = Box([0.0, 0.0], [Lx, Ly], periodic=True)
        x0 = lattice(box, (nx, ny))
        khat = np.array([c, s])
        that = np.array([-s, c])

    config = Config(box=box) if config is None else config.replace(box=box)
    if energy_variable is not None:
        config_changes["energy_variable"] = energy_variable
    config_changes.setdefault("borve_correction", True)
    config = config.replace(gamma=gamma, **config_changes)
    n = x0.shape[0]
    spacing = np.asarray(box.size) / (np.array([resolution]) if ndim == 1 else np.array([nx, ny]))
    m = rho0 * float(box.volume) / n / lattice_density_factor(config.kernel, float(config.hfact),
                                                                spacing)

    s0 = x0 @ khat
    s_new = _phase_of_mass(s0, rho0, amplitude * R["rho"])
    x = x0 + (s_new - s0)[:, None] * khat[None, :]
    x = np.asarray(box.wrap(x))  # (in numpy: nothing compiled)
    phase = np.sin(2 * np.pi * (x @ khat))

    def along(q0, key):
        return q0 + amplitude * R[key] * phase

    v_par = along(v0, "vx")
    v_perp = along(0.0, "vy")
    v_z = along(0.0, "vz")
    B_par = np.full(n, float(B0[0]))
    B_perp = along(float(B0[1]), "By")
    B_z = along(float(B0[2]), "Bz")
    if ndim == 1:
        v = np.stack([v_par, v_perp, v_z], -1)
        B = np.stack([B_par, B_perp, B_z], -1)
    else:
        v = np.stack([v_par * khat[0] + v_perp * that[0], v_par * khat[1] + v_perp * that[1],
                      v_z], -1)
        B = np.stack([B_par * khat[0] + B_perp * that[0], B_par * khat[1] + B_perp * that[1],
                      B_z], -1)
    rho_target = rho0 + amplitude * R["rho"] * phase
    h0 = float(config.hfact) * (m / rho_target) ** (1.0 / ndim)
    if not isentropic:
        return make_particles(config, x, m, v=v, B=B, P=along(P0, "P"), h=h0)
    # isentropic: u from P0 (rho/rho0)^gamma at the solved density
    probe, config = make_particles(config, x, m, v=v, B=B, P=P0, h=h0)
    rho = np.asarray(probe.rho)
    P = P0 * (rho / rho0) ** gamma
    return make_particles(config.replace(neighbours=None), x, m, v=v, B=B, P=P,
                          h=np.asarray(probe.h))
