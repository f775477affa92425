"""Constrained hyperbolic/parabolic divergence cleaning for the B/rho scheme.

Tricco & Price (2012, J. Comput. Phys. 231, 7214; "TP12") with the cleaning field evolved as
psi_hat = psi / c_h (Tricco, Price & Bate 2016, J. Comput. Phys. 322, 326; "TPB16"), as
Phantom does it. ``Particles.psi`` holds psi_hat; psi_a = c_h,a psi_hat_a.

Equations (grad-h form, coef_a = 1/(Omega_a rho_a^2), grad_a W_ab(h) = F_ab(h) r_hat_ab):

    cleaning speed   c_h,a = f_over sqrt(c_a^2 + v_A,a^2)      (per particle, TPB16; or its
                     maximum over the particles with ``Config.cleaning_speed="global"``)
    induction        d(B/rho)_a/dt += -G_a,
                     G_a = sum_b m_b [psi_a coef_a grad_a W_ab(h_a)
                                      + psi_b coef_b grad_a W_ab(h_b)]   (~ (grad psi)_a / rho_a;
                     the "symmetric" gradient, TP12 eq. 37 divided by rho_a)
    cleaning field   d psi_hat_a/dt = -c_h,a (div B)_a                   (hyperbolic)
                                      - sigma c_h,a psi_hat_a / h_a      (parabolic, 1/tau)
                                      - psi_hat_a (div v)_a / 2          (TPB16 eq. 23)
                     (div B)_a = -(1/(Omega_a rho_a)) sum_b m_b (B_a - B_b) . grad_a W_ab(h_a)
                     (the "difference" divergence, `jspmhd.gradients`), and
                     (div v)_a = -(1/rho_a) d rho_a/dt of the density sum (exact continuity).
    energy variable  de_a/dt += B_a . (d(B/rho)_a/dt)_clean = -B_a . G_a  (u is unchanged)
    heating (option) du_a/dt += sigma c_h,a psi_hat_a^2 / (rho_a h_a) >= 0, also in de_a/dt
                     (``Config.cleaning_heating``: the parabolic loss goes into u)

Cleaning energy (the form used everywhere here):

    E_psi = sum_a m_a psi_hat_a^2 / (2 rho_a)     [= sum_a m_a psi_a^2 / (2 rho_a c_h,a^2)]

Proof that the hyperbolic part conserves E + E_psi exactly (any c_h,a, grad-h included).
The magnetic energy sum_a m_a rho_a |B/rho|_a^2 / 2 changes through the cleaning term at
rate sum_a m_a B_a . (-G_a). Swapping a and b in the psi_b part of the double sum and using
grad_b W_ba(h_a) = -grad_a W_ab(h_a):

    sum_a m_a B_a . G_a = sum_a m_a psi_a coef_a sum_b m_b (B_a - B_b) . grad_a W_ab(h_a)
                        = -sum_a m_a psi_a (div B)_a / rho_a,

so dE_mag/dt|clean = +sum_a m_a psi_a (div B)_a / rho_a. The cleaning energy changes by

    dE_psi/dt = sum_a m_a psi_hat_a (d psi_hat_a/dt) / rho_a
                - sum_a m_a psi_hat_a^2 (d rho_a/dt) / (2 rho_a^2),

whose hyperbolic part is -sum_a m_a c_h,a psi_hat_a (div B)_a / rho_a = -sum_a m_a psi_a
(div B)_a / rho_a (cancels the magnetic term exactly), whose div v part
-sum_a m_a psi_hat_a^2 (div v)_a / (2 rho_a) cancels the density term exactly because
(div v)_a = -(d rho_a/dt)/rho_a, and whose parabolic part is the dissipation

    dE/dt|parabolic = -sum_a m_a sigma c_h,a psi_hat_a^2 / (rho_a h_a) <= 0,

which the optional heating returns to u exactly (then E + E_psi is conserved by all of it).

Because psi_hat (not psi) is evolved, E_psi does not contain c_h: a c_h that varies in space
and time needs no extra term (TPB16 sec. 3). Momentum is untouched (no force term).

Why per particle by default and not a global c_h = max fast speed (TP12): the proof holds for any
c_h,a, evolving psi/c_h is what TPB16 introduced so that c_h may vary in space and time, the
time step already resolves each particle's own fast speed (c_h enters v_sig), and divergence
errors then travel at the local wave speed and decay on the local time h/(sigma c_h,a)
instead of on the fastest particle's, which in a strongly magnetised region would set
everything elsewhere.

Vectors are component-first (see `jspmhd._pairs`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from ._pairs import pad3

__all__ = ["cleaning_speed", "cleaning_induction", "psi_rate", "cleaning_energy",
           "cleaning_dissipation"]


def cleaning_speed(fast_speed: Array, overclean, kind: str = "local", free=None,
                   largest=jnp.max) -> Array:
    """The cleaning speed c_h, (N,).

    Args: fast_speed sqrt(c^2 + v_A^2), (N,); overclean (Phantom's overcleanfac, scalar);
    kind: ``"local"``, c_h,a = overclean * fast_speed_a (TPB16), or ``"global"``, the
    largest value over the ``free`` (N,) bool particles for all (TP12); largest: the
    reduction to that value (over every device's particles in a decomposition).
    """
    c_h = overclean * fast_speed
    if kind == "global":
        mask = jnp.ones(c_h.shape, bool) if free is None else free
        c_h = jnp.broadcast_to(largest(jnp.where(mask, c_h, 0.0)), c_h.shape)
    return c_h


def cleaning_induction(m_b, psi_a, psi_b, gradW_a, gradW_b, coef_a, coef_b) -> Array:
    """The cleaning term of d(B/rho)/dt, -G_a (see the module doc), (3, N).

    Args: m_b (N, K); psi_a (N,) and psi_b (N, K): psi = c_h psi_hat; gradW_a, gradW_b
    (ndim, N, K) with h_a and h_b; coef_a (N,), coef_b (N, K): 1/(Omega rho^2).
    """
    w = (m_b * psi_a[:, None] * coef_a[:, None])[None] * gradW_a \
        + (m_b * psi_b * coef_b)[None] * gradW_b
    return -pad3(jnp.sum(w, axis=-1))


def psi_rate(psi_hat, c_h, div_B, div_v, h, sigma) -> tuple[Array, Array]:
    """d psi_hat/dt and its parabolic part, each (N,).

    Args: psi_hat, c_h, div_B (difference form), div_v (= -(d rho/dt)/rho), h: (N,);
    sigma: the decay factor (scalar).

    Returns: (total rate, parabolic part -sigma c_h psi_hat / h).
    """
    decay = -sigma * c_h * psi_hat / h
    return -c_h * div_B + decay - 0.5 * psi_hat * div_v, decay


def cleaning_terms(m, rho, psi_hat) -> Array:
    """m_a psi_hat_a^2 / rho_a, (N,): twice each particle's share of `cleaning_energy`."""
    return m * psi_hat**2 / rho


def cleaning_energy(m, rho, psi_hat) -> Array:
    """E_psi = sum_a m_a psi_hat_a^2 / (2 rho_a) (scalar)."""
    return 0.5 * jnp.sum(cleaning_terms(m, rho, psi_hat))


def cleaning_dissipation(m, rho, psi_hat, dpsidt_decay) -> Array:
    """dE/dt of the parabolic term, sum_a m_a psi_hat_a (d psi_hat_a/dt)_decay / rho_a
    = -sum_a m_a sigma c_h,a psi_hat_a^2 / (rho_a h_a) <= 0 (scalar)."""
    return jnp.sum(m * psi_hat * dpsidt_decay / rho)
