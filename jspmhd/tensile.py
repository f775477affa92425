"""The tensile-instability correction (eqs. 14-15).

R_ab^ij = -R_ab B^i B^j with R_ab = eps (W(r_ab, hbar) / W(dp, hbar))^n. The pair smoothing
length is hbar = (h_a + h_b)/2 and the mean spacing dp = hbar/hfact, so that
R_ab = eps (w(r_ab/hbar) / w(1/hfact))^n is symmetric in a and b (momentum stays exactly
conserved) and independent of the kernel normalisation.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array

__all__ = ["tensile_factor", "tensile_factor_or_zero"]


def tensile_factor(kernel, r: Array, h_a: Array, h_b: Array, hfact, eps, n) -> Array:
    """R_ab (eq. 15), broadcasting; zero outside the kernel support.

    Args:
        kernel: the smoothing kernel.
        r: pair separations, e.g. (N, K).
        h_a, h_b: smoothing lengths broadcastable to r.
        hfact: h = hfact (m/rho)^(1/nu), fixes dp = hbar/hfact.
        eps, n: strength and exponent (differentiable, gradient-safe where W = 0).

    Returns: R_ab, shape of r.
    """
    hbar = 0.5 * (h_a + h_b)
    ratio = kernel.shape(r / hbar) / kernel.shape(1.0 / hfact)
    positive = ratio > 0
    safe = jnp.where(positive, ratio, 1.0)
    return jnp.where(positive, eps * safe**n, 0.0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def tensile_factor_or_zero(kernel, r: Array, h_a: Array, h_b: Array, hfact, eps, n) -> Array:
    """`tensile_factor`, with the pair arithmetic (a power per pair) skipped where eps = 0.

    Same values as `tensile_factor`; its derivatives are those of `tensile_factor` at every
    eps, eps = 0 included (dR/deps = (W_ab/W(dp))^n there, so gradient-based tuning can leave
    eps = 0), because the skip is in the primal computation only.
    """
    return jax.lax.cond(jnp.any(eps != 0), lambda: tensile_factor(kernel, r, h_a, h_b, hfact,
                                                                  eps, n),
                        lambda: jnp.zeros(jnp.broadcast_shapes(r.shape, jnp.shape(h_a),
                                                               jnp.shape(h_b)), r.dtype))


@tensile_factor_or_zero.defjvp
def _tensile_factor_jvp(kernel, primals, tangents):
    return jax.jvp(lambda *a: tensile_factor(kernel, *a), primals, tangents)
