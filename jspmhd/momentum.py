"""The momentum equation (13) from the MHD stress (3), in grad-h form.

    dv_a/dt = sum_b m_b [ S_a/(Omega_a rho_a^2) . grad W_ab(h_a)
                        + S_b/(Omega_b rho_b^2) . grad W_ab(h_b) ],
    S^ij = -(P + B^2/2) delta^ij + B^i B^j.

With ``Config.borve_correction`` the divergence term in the same symmetric form as the
anisotropic force,

    (div B)_a^sym = sum_b m_b [ B_a . grad W_ab(h_a)/(Omega_a rho_a^2)
                              + B_b . grad W_ab(h_b)/(Omega_b rho_b^2) ],

(~ (div B)_a / rho_a) times B_a is subtracted from dv_a/dt (Borve, Omang & Trulsen 2001;
Price 2012, sec. 4.1): it is the part of (13) that makes the force tensile where B^2/2 > P.

Only the first nu components of B take part in B . grad W; the force has 3 components.
Vectors are component-first (see `jspmhd._pairs`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from ._pairs import dot, pad3

__all__ = [
    "stress_projections",
    "momentum_rate",
    "tensile_acceleration",
    "divergence_B_symmetric",
]


def stress_projections(P: Array, B: Array, coef: Array, gradW: Array):
    """Split S^ij grad_j W / (Omega rho^2) into its isotropic and anisotropic parts.

    Args:
        P: pressure, (N, 1) for particle a or (N, K) for the neighbours b.
        B: magnetic field, (3, N, 1) or (3, N, K).
        coef: 1/(Omega rho^2), shaped like P.
        gradW: kernel gradient, (ndim, N, K).

    Returns:
        (iso, aniso), each (3, N, K): iso = -(P + B^2/2) coef grad W (padded),
        aniso = coef B (B . grad W).
    """
    ptot = P + 0.5 * dot(B, B)
    iso = -(ptot * coef)[None] * pad3(gradW)
    aniso = (coef * dot(B, gradW, gradW.shape[0]))[None] * B
    return iso, aniso


def momentum_rate(m_b: Array, iso_a, aniso_a, iso_b, aniso_b) -> Array:
    """Conservative acceleration (13) without the tensile term, (3, N).

    Args: m_b (N, K) neighbour masses (zero for padding); the (3, N, K) projections of
    `stress_projections` for a (with h_a) and b (with h_b).
    """
    return jnp.sum(m_b[None] * (iso_a + aniso_a + iso_b + aniso_b), axis=-1)


def tensile_acceleration(m_b: Array, R: Array, aniso_a, aniso_b) -> Array:
    """Acceleration of the correction R_ij = -R B_i B_j added to S in (13), (3, N)."""
    return -jnp.sum((m_b * R)[None] * (aniso_a + aniso_b), axis=-1)


def divergence_B_symmetric(m_b: Array, B_a, B_b, gradW_a, gradW_b, coef_a, coef_b) -> Array:
    """The symmetric divergence estimate (~ (div B)_a / rho_a) that multiplies B_a in the
    force (Borve correction), (N,).

    Args: m_b (N, K); B_a (3, N, 1), B_b (3, N, K); gradW_a, gradW_b (ndim, N, K) with h_a
    and h_b; coef_a (N,) and coef_b (N, K): 1/(Omega rho^2).

    Returns: sum_b m_b [B_a . grad W(h_a) coef_a + B_b . grad W(h_b) coef_b], (N,); B_a times
    it is the acceleration subtracted from (13).
    """
    ndim = gradW_a.shape[0]
    return jnp.sum(m_b * (coef_a[:, None] * dot(B_a, gradW_a, ndim)
                          + coef_b * dot(B_b, gradW_b, ndim)), axis=-1)
