"""The MHD rotor (Balsara & Spicer 1999, the "first rotor" of Toth 2000)."""

from __future__ import annotations

import numpy as np

from .._config import Config
from .._state import Box
from ..setup import lattice, make_particles
from ._registry import default_config, register_problem

__all__ = ["rotor", "rotor_profile"]


def rotor_profile(x, *, rho_in=10.0, rho_out=1.0, r0=0.1, r1=0.115, v0=2.0):
    """Density and velocity of the rotor at positions x (N, 2) centred on the origin:
    rho = rho_in, v = (v0/r0) (-y, x) for r < r0; a linear taper f = (r1 - r)/(r1 - r0),
    rho = rho_out + (rho_in - rho_out) f, v = f v0 (-y, x)/r for r0 <= r < r1; rho_out and
    v = 0 outside. Returns (rho (N,), v (N, 3))."""
    x = np.asarray(x, dtype=float)
    r = np.sqrt(np.sum(x**2, axis=-1))
    f = np.clip((r1 - r) / (r1 - r0), 0.0, 1.0)
    rho = rho_out + (rho_in - rho_out) * f
    speed_over_r = np.where(r < r0, v0 / r0, f * v0 / np.where(r > 0, r, 1.0))
    v = np.zeros((len(x), 3))
    v[:, 0] = -speed_over_r * x[:, 1]
    v[:, 1] = speed_over_r * x[:, 0]
    return rho, v


@register_problem(
    "rotor",
    description="2D MHD rotor (Balsara & Spicer 1999): dense disc spinning at v0 = 2, "
    "Bx = 5/sqrt(4 pi)",
    t_end=0.15,
    ndim=2,
)
def rotor(
    resolution: float = 100.0 * np.sqrt(10.0),
    *,
    rho_in: float = 10.0,
    rho_out: float = 1.0,
    r0: float = 0.1,
    r1: float = 0.115,
    v0: float = 2.0,
    P0: float = 1.0,
    B0: float = 5.0 / np.sqrt(4.0 * np.pi),
    gamma: float = 1.4,
    config: Config | None = None,
    **config_changes,
):
    """The rotor: a disc of radius r0 = 0.1 with rho = 10 rotating rigidly at angular
    velocity v0/r0 = 20, a linear taper to rho = 1, v = 0 at r1 = 0.115, uniform P = 1 and
    B = (5/sqrt(4 pi), 0, 0), gamma = 1.4, in the periodic box [-0.5, 0.5]^2; t_end = 0.15.

    Equal-mass particles: the ambient medium is a square lattice of
    n = round(resolution / sqrt(rho_in/rho_out)) particles per side (100 by default); the
    disc r < r0 is a finer square lattice with spacing smaller by sqrt(rho_in/rho_out)
    (``resolution`` particles per unit length), cut out of the coarse one. The taper
    (narrower than two coarse spacings) is carried by the coarse particles and the kernel
    smoothing: its velocity profile is applied, its density comes from the particle spacing.

    Args:
        resolution: particles per unit length in the dense disc (100 sqrt 10).
        rho_in, rho_out, r0, r1, v0, P0, B0, gamma: the problem's parameters.
        config: base `Config` (default: `MHD_DEFAULTS` on the seed defaults);
            **config_changes: passed to ``Config.replace``.

    Returns: (particles, config).
    """
    box = Box([-0.5, -0.5], [0.5, 0.5], periodic=True)
    config = default_config(box, config, gamma=gamma, **config_changes)
    contrast = np.sqrt(rho_in / rho_out)
    n_out = max(int(round(resolution / contrast)), 4)
    dx_out = 1.0 / n_out
    m = rho_out * dx_out**2
    dx_in = np.sqrt(m / rho_in)
    coarse = lattice(box, n_out)
    coarse = coarse[np.sqrt(np.sum(coarse**2, -1)) >= r0]
    k = int(np.ceil(r0 / dx_in)) + 1
    axis = (np.arange(-k, k) + 0.5) * dx_in
    fine = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    fine = fine[np.sqrt(np.sum(fine**2, -1)) < r0]
    x = np.concatenate([fine, coarse])
    rho, v = rotor_profile(x, rho_in=rho_in, rho_out=rho_out, r0=r0, r1=r1, v0=v0)
    B = np.zeros((len(x), 3))
    B[:, 0] = B0
    # the first guess from each particle's own lattice spacing (the taper's density comes
    # from the coarse spacing, not from rotor_profile): the setup's h solve then converges
    # in one pass (from the profile's density it hit its bound in the taper, and a second
    # pass, with its own compile, took the setup 3.7 -> 2.2 s)
    spacing = np.concatenate([np.full(len(fine), dx_in), np.full(len(coarse), dx_out)])
    h0 = float(config.hfact) * spacing
    return make_particles(config, x, m, v=v, B=B, P=P0, h=h0)
