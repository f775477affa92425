"""Artificial viscosity, resistivity and conductivity in the signal-velocity form of
Price & Monaghan (2004a, 2005), as ndspmhd does it.

Pair averages: rho_bar = (rho_a + rho_b)/2, F_bar = (F_ab(h_a)/Omega_a + F_ab(h_b)/Omega_b)/2
(F = dW/dr <= 0), alpha_bar = (alpha_a + alpha_b)/2.
Signal speed: v_sig = (c_f,a + c_f,b - beta min(v_ab . r_hat, 0))/2 with the fast
magnetosonic speeds along r_hat; the resistive term uses the same v_sig (or, with
``resistivity_signal="shear"``, v_sig,B = |v_ab x r_hat| as Phantom does; with
``"velocity"``, v_sig,B = |v_ab| as ndspmhd's shock tubes), the conductivity
v_sig,u = sqrt(|P_a - P_b| / rho_bar).

    viscosity   dv_a/dt    += sum_b m_b alpha v_sig (v_ab.r) F_bar r_hat / rho_bar  (v_ab.r < 0)
    resistivity d(B/rho)_a += sum_b m_b alpha_B v_sig (B_a - B_b) F_bar / rho_bar^2
    conduction  du_a/dt    += sum_b m_b alpha_u v_sig,u (u_a - u_b) F_bar / rho_bar
    heating     du_a/dt    += -1/2 sum_b m_b F_bar/rho_bar [alpha v_sig (v_ab.r)^2
                                                  + alpha_B v_sig |B_a - B_b|^2 / rho_bar]
Each heating term is >= 0. In the total-energy equation the same terms enter in the
antisymmetric pair form (v_a + v_b)/2, (B_a^2 - B_b^2)/2, so sum_a m_a de_a/dt = 0 exactly.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array

from ._pairs import dot, pad3, safe_sqrt

__all__ = ["fast_speed_along", "DissipationRates", "dissipation_rates"]


def fast_speed_along(c: Array, B: Array, rho: Array, rhat: Array) -> Array:
    """Fast magnetosonic speed along r_hat.

    c_f^2 = [(c^2 + v_A^2) + sqrt((c^2 + v_A^2)^2 - 4 c^2 (B.r_hat)^2/rho)]/2.

    Args: c, rho (N, 1) or (N, K); B (3, N, 1) or (3, N, K); rhat (ndim, N, K).
    Returns: c_f, (N, K).
    """
    # one division, shared: with rho (N, 1) a row's, not one per pair slot; the pair passes
    # spent more on these divisions than on the two square roots
    inv_rho = 1.0 / rho
    vA2 = dot(B, B) * inv_rho
    s = c**2 + vA2
    bn2 = dot(B, rhat, rhat.shape[0]) ** 2 * inv_rho
    disc = s**2 - 4.0 * c**2 * bn2
    return safe_sqrt(0.5 * (s + safe_sqrt(disc)))


class DissipationRates(eqx.Module):
    """Attributes: dvdt (3, N), dBrhodt (3, N), heating (N,) (viscous + resistive, >= 0
    particle by particle), conduction (N,), dedt (N,) (the total-energy rate, antisymmetric
    pair form)."""

    dvdt: Array
    dBrhodt: Array
    heating: Array
    conduction: Array
    dedt: Array

    @property
    def dudt(self) -> Array:
        """Thermal-energy rate: heating + conduction, (N,)."""
        return self.heating + self.conduction


def dissipation_rates(
    *,
    m_b,
    rhat,
    v_a,
    v_b,
    B_a,
    B_b,
    u_a,
    u_b,
    P_a,
    P_b,
    rho_a,
    rho_b,
    Fbar,
    cf_a,
    cf_b,
    alpha_a,
    alpha_b,
    alphaB_a,
    alphaB_b,
    alphau_a,
    alphau_b,
    beta,
    resistivity_signal="fast",
) -> DissipationRates:
    """All dissipative rates.

    Per-particle scalars for a are (N,), vectors (3, N, 1); neighbour scalars are (N, K),
    vectors (3, N, K); rhat is (ndim, N, K); m_b is zero for padding. cf_a and cf_b are the
    fast speeds along r_hat of a and b, both (N, K). ``resistivity_signal`` (static):
    ``"fast"`` uses v_sig for the resistivity too, ``"shear"`` uses |v_ab x r_hat|,
    ``"velocity"`` uses |v_ab| (all three components).
    """
    ndim = rhat.shape[0]
    v_ab = v_a - v_b
    vdotr = dot(v_ab, rhat, ndim)
    approaching = vdotr < 0
    vsig = 0.5 * (cf_a + cf_b - beta * jnp.minimum(vdotr, 0.0))
    inv_rhobar = 2.0 / (rho_a[:, None] + rho_b)

    # viscosity
    alpha = 0.5 * (alpha_a[:, None] + alpha_b)
    q_visc = jnp.where(approaching, alpha * vsig * inv_rhobar * Fbar * vdotr, 0.0)
    mq = m_b * q_visc
    dvdt = jnp.sum(mq[None] * pad3(rhat), axis=-1)
    heat_visc = -0.5 * jnp.sum(mq * vdotr, axis=-1)
    vmean_r = 0.5 * dot(v_a + v_b, rhat, ndim)
    de_visc = jnp.sum(mq * vmean_r, axis=-1)

    # resistivity
    alphaB = 0.5 * (alphaB_a[:, None] + alphaB_b)
    if resistivity_signal == "shear":  # |v_ab x r_hat| (Price et al. 2018)
        v_perp = v_ab - vdotr[None] * pad3(rhat)
        vsig_B = safe_sqrt(dot(v_perp, v_perp))
    elif resistivity_signal == "velocity":  # |v_a - v_b|
        vsig_B = safe_sqrt(dot(v_ab, v_ab))
    else:
        vsig_B = vsig
    mq_res = m_b * alphaB * vsig_B * inv_rhobar**2 * Fbar
    B_ab = B_a - B_b
    dBrhodt = jnp.sum(mq_res[None] * B_ab, axis=-1)
    heat_res = -0.5 * jnp.sum(mq_res * dot(B_ab, B_ab), axis=-1)
    dB2 = 0.5 * (dot(B_a, B_a) - dot(B_b, B_b))
    de_res = jnp.sum(mq_res * dB2, axis=-1)

    # conductivity
    alphau = 0.5 * (alphau_a[:, None] + alphau_b)
    vsig_u = safe_sqrt(jnp.abs(P_a[:, None] - P_b) * inv_rhobar)
    q_cond = alphau * vsig_u * inv_rhobar * Fbar
    du_cond = jnp.sum(m_b * q_cond * (u_a[:, None] - u_b), axis=-1)

    return DissipationRates(
        dvdt=dvdt,
        dBrhodt=dBrhodt,
        heating=heat_visc + heat_res,
        conduction=du_cond,
        dedt=de_visc + de_res + du_cond,
    )
