"""Density by summation with variable smoothing length (eq. 12, grad-h form).

h_a and rho_a are solved together by Newton-Raphson on
    f_a(h) = m_a (hfact/h)^nu - sum_b m_b W(r_ab, h)        (sum includes b = a),
to a relative tolerance in h. The solve is made differentiable by implicit differentiation
(`jax.custom_jvp`): f_a depends on h_a alone, so dh_a = -(df_a/dtheta . dtheta)/(df_a/dh_a).
Its iterations are never differentiated, so forward and reverse mode both work and are exact
at the converged root.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._pairs import gather, pair_geometry
from .kernels import AbstractKernel

__all__ = [
    "solve_smoothing_length",
    "density_sum",
    "DensityResult",
    "density",
    "density_on_list",
]


def _residual(kernel, ndim, r, m, m_b, hfact, h):
    """f(h) = m (hfact/h)^nu - sum_b m_b W(r, h) - m W(0, h), (N,)."""
    w_self = kernel.value(jnp.zeros_like(h), h, ndim)
    rho_sum = m * w_self + jnp.sum(m_b * kernel.value(r, h[:, None], ndim), axis=-1)
    return m * (hfact / h) ** ndim - rho_sum


def _residual_dh(kernel, ndim, r, m, m_b, hfact, h):
    """df/dh, (N,) (f_a depends on h_a only)."""
    dw_self = kernel.dh(jnp.zeros_like(h), h, ndim)
    drho = m * dw_self + jnp.sum(m_b * kernel.dh(r, h[:, None], ndim), axis=-1)
    return -ndim * m * (hfact / h) ** ndim / h - drho


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3))
def solve_smoothing_length(
    kernel: AbstractKernel,
    ndim: int,
    tolerance: float,
    max_iterations: int,
    r: Array,
    m: Array,
    m_b: Array,
    hfact: Array,
    h0: Array,
    h_upper: Array,
):
    """Solve for h by Newton-Raphson.

    Args:
        kernel, ndim, tolerance, max_iterations: static settings.
        r: pair separations (N, K) from the neighbour list.
        m: masses (N,); m_b: neighbour masses (N, K), zero for padding.
        hfact: scalar.
        h0: initial guess (N,).
        h_upper: largest h the neighbour list is valid for (N,); steps are clamped to it.

    Returns:
        (h (N,), info (3,)): info = (iterations, max relative change of the last step,
        1.0 if some h sits at ``h_upper`` (the list must be rebuilt) else 0.0).
    """
    h0 = jnp.minimum(h0, h_upper)

    def step(h):
        f = _residual(kernel, ndim, r, m, m_b, hfact, h)
        df = _residual_dh(kernel, ndim, r, m, m_b, hfact, h)
        safe = jnp.where(df < 0, df, -1.0)
        h_new = jnp.where(df < 0, h - f / safe, 1.2 * h)  # f' >= 0: not Newton-safe, grow
        h_new = jnp.clip(h_new, 0.7 * h, 1.3 * h)  # damp wild steps
        h_new = jnp.minimum(h_new, h_upper)
        return h_new

    def cond(state):
        _, it, change = state
        return (it < max_iterations) & (change > tolerance)

    def body(state):
        h, it, _ = state
        h_new = step(h)
        change = jnp.max(jnp.abs(h_new - h) / h).astype(h.dtype)
        return h_new, it + 1, change

    init = (h0, jnp.asarray(0), jnp.asarray(jnp.inf, dtype=h0.dtype))
    h, it, change = jax.lax.while_loop(cond, body, init)
    at_upper = jnp.any(h >= h_upper * (1.0 - 1e-12))
    info = jnp.stack(
        [it.astype(h.dtype), change.astype(h.dtype), at_upper.astype(h.dtype)]
    )
    return h, info


@solve_smoothing_length.defjvp
def _solve_jvp(kernel, ndim, tolerance, max_iterations, primals, tangents):
    r, m, m_b, hfact, h0, h_upper = primals
    dr, dm, dm_b, dhfact, _, _ = tangents
    h, info = solve_smoothing_length(
        kernel, ndim, tolerance, max_iterations, r, m, m_b, hfact, h0, h_upper
    )
    dfdh = _residual_dh(kernel, ndim, r, m, m_b, hfact, h)
    _, df = jax.jvp(
        lambda r_, m_, mb_, hf_: _residual(kernel, ndim, r_, m_, mb_, hf_, h),
        (r, m, m_b, hfact),
        (dr, dm, dm_b, dhfact),
    )
    dh = -df / dfdh
    return (h, info), (dh, jnp.zeros_like(info))


def density_sum(kernel, ndim, r, m, m_b, h):
    """rho_a = sum_b m_b W(r_ab, h_a) including self (eq. 12), (N,)."""
    w_self = kernel.value(jnp.zeros_like(h), h, ndim)
    return m * w_self + jnp.sum(m_b * kernel.value(r, h[:, None], ndim), axis=-1)


class DensityResult(eqx.Module):
    """Attributes: h, rho, omega (grad-h factor), all (N,); info (3,) from the solve."""

    h: Array
    rho: Array
    omega: Array
    info: Array


def density(kernel, ndim, r, m, m_b, hfact, h0, h_upper, *, tolerance, max_iterations):
    """Solve h, then rho (eq. 12) and Omega_a = 1 + h_a/(nu rho_a) sum_b m_b dW_ab/dh_a.

    Args: as `solve_smoothing_length`. Returns: `DensityResult`.
    """
    h, info = solve_smoothing_length(
        kernel, ndim, tolerance, max_iterations, r, m, m_b, hfact, h0, h_upper
    )
    rho = density_sum(kernel, ndim, r, m, m_b, h)
    dw_self = kernel.dh(jnp.zeros_like(h), h, ndim)
    drho_dh = m * dw_self + jnp.sum(m_b * kernel.dh(r, h[:, None], ndim), axis=-1)
    omega = 1.0 + h / (ndim * rho) * drho_dh
    return DensityResult(h=h, rho=rho, omega=omega, info=info)


def density_on_list(x: Array, m: Array, idx: Array, h0: Array, config, *, skin=None):
    """Pair geometry, neighbour masses and the h/rho solve of positions on a neighbour list.

    Args:
        x: positions (N, ndim); m: masses (N,); idx: neighbour indices (N, K) padded with N.
        h0: first guess of h (N,); the solve looks for h below ``h0 (1 + skin)``.
        config: the `Config` (box, kernel, hfact, tolerances).
        skin: the list's relative skin (default ``config.neighbours.skin``).

    Returns:
        (pairs, m_b, result): the `jspmhd._pairs.Pairs`, the (N, K) neighbour masses (0 for
        padding) and the `DensityResult`.
    """
    skin = config.neighbours.skin if skin is None else skin
    pairs = pair_geometry(x, idx, config.box)
    m_b = jnp.where(pairs.mask, gather(m, idx), 0.0)
    result = density(config.kernel, config.box.ndim, pairs.r, m, m_b, config.hfact, h0,
                     h0 * (1.0 + skin), tolerance=config.density_tolerance,
                     max_iterations=config.max_density_iterations)
    return pairs, m_b, result
