"""Global diagnostics: energies, momenta, integral of B and the divergence error."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from ._config import Config
from ._pairs import safe_sqrt
from ._state import Particles
from .cleaning import cleaning_terms
from .equations import Derivatives, derivatives, internal_energy

__all__ = ["diagnostics", "diagnostics_from"]


def diagnostics_from(particles: Particles, config: Config, deriv: Derivatives) -> dict[str, Array]:
    """Diagnostics from a state and its `Derivatives` (no extra neighbour pass; jit-able).

    Returns a dict of scalars (and 3-vectors for momenta and integrals):
        kinetic_energy, thermal_energy, magnetic_energy, cleaning_energy
        (sum m (psi/c_h)^2 / (2 rho), `jspmhd.cleaning`; 0 without cleaning), total_energy
        (the sum of the four: the quantity the hyperbolic cleaning conserves),
        momentum (3,), angular_momentum (3,) (about the origin, positions padded to 3D),
        B_integral (3,) = sum (m/rho) B, divB_mean and divB_max of h |div B| / |B|.
    """
    m, v, rho = particles.m, particles.v, deriv.rho
    B = particles.Brho * rho[:, None]
    u = internal_energy(particles, rho)
    x3 = jnp.pad(particles.x, ((0, 0), (0, 3 - particles.ndim)))
    Bmag = safe_sqrt(jnp.sum(B**2, axis=-1))
    err = jnp.where(Bmag > 0, deriv.h * jnp.abs(deriv.gradients.div_B)
                    / jnp.where(Bmag > 0, Bmag, 1.0), 0.0)
    # every sum over the particles as one reduction of (N, 14) columns: XLA:CPU compiles a
    # long sum as a tree of reduce-windows, LLVM modules of their own, once per reduction
    # (each column is summed as it would be alone)
    columns = jnp.concatenate([
        jnp.stack([m * jnp.sum(v**2, axis=-1), m * u, m * jnp.sum(B**2, axis=-1) / rho,
                   cleaning_terms(m, rho, particles.psi), err], axis=-1),
        m[:, None] * v, m[:, None] * jnp.cross(x3, v), (m / rho)[:, None] * B], axis=-1)
    sums = jnp.sum(columns, axis=0)
    ekin, etherm, emag, eclean = 0.5 * sums[0], sums[1], 0.5 * sums[2], 0.5 * sums[3]
    return {
        "kinetic_energy": ekin,
        "thermal_energy": etherm,
        "magnetic_energy": emag,
        "cleaning_energy": eclean,
        "total_energy": ekin + etherm + emag + eclean,
        "momentum": sums[5:8],
        "angular_momentum": sums[8:11],
        "B_integral": sums[11:14],
        "divB_mean": sums[4] / err.shape[0],
        "divB_max": jnp.max(err),
    }


def diagnostics(particles: Particles, config: Config) -> dict[str, Array]:
    """Diagnostics of a state (runs one `derivatives` evaluation for rho, h and div B).

    Args: particles, config. Returns: see `diagnostics_from`.
    """
    return diagnostics_from(particles, config, derivatives(particles, config))
