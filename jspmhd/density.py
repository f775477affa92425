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

from ._halo import LOCAL
from ._pairs import block_pairs, gather, pair_geometry
from .kernels import AbstractKernel

__all__ = [
    "solve_smoothing_length",
    "density_sum",
    "DensityResult",
    "density",
    "density_on_list",
    "density_on_rows",
    "PairRows",
    "tolerance_for",
    "unconverged",
]


def tolerance_for(tolerance: float, dtype) -> float:
    """The relative tolerance of the h solve at a floating-point precision: the configured
    one, but no tighter than 64 ulp of ``dtype`` (float32: 7.6e-6; at float64 the default
    1e-8 is kept), so that a float32 state converges instead of exhausting the iterations."""
    return max(float(tolerance), 64.0 * float(jnp.finfo(dtype).eps))


class PairRows(eqx.Module):
    """The separations and neighbour masses of every pair of a neighbour list: the main rows
    (N, K) and the tail rows (M, K2) of the particles with more neighbours than K (see
    `jspmhd.neighbours.NeighbourList`). Sums over a particle's neighbours add its tail row.

    Attributes: r, m_b (N, K); tail_r, tail_m_b (M, K2); tail_ids (M,) int (padded with N);
    tail_slot (N,) int (M where a particle has no tail row).
    """

    r: Array
    m_b: Array
    tail_r: Array
    tail_m_b: Array
    tail_ids: Array
    tail_slot: Array

    @classmethod
    def dense(cls, r: Array, m_b: Array) -> PairRows:
        """Rows without a tail: r and m_b (N, K)."""
        n = r.shape[0]
        return cls(r=r, m_b=m_b, tail_r=jnp.zeros((0, 0), r.dtype),
                   tail_m_b=jnp.zeros((0, 0), m_b.dtype), tail_ids=jnp.zeros((0,), jnp.int32),
                   tail_slot=jnp.zeros((n,), jnp.int32))

    def sum(self, f, h: Array) -> Array:
        """sum_b m_b f(r_ab, h_a) per particle a, (N,); f broadcasts (rows, K) with (rows, 1)."""
        total = jnp.sum(self.m_b * f(self.r, h[:, None]), axis=-1)
        if self.tail_ids.shape[0] == 0:
            return total
        h_t = h[jnp.minimum(self.tail_ids, h.shape[0] - 1)]
        tail = jnp.sum(self.tail_m_b * f(self.tail_r, h_t[:, None]), axis=-1)
        return total + jnp.concatenate([tail, jnp.zeros((1,), tail.dtype)])[self.tail_slot]


def _rows(r, m_b) -> PairRows:
    return r if isinstance(r, PairRows) else PairRows.dense(r, m_b)


def _residual(kernel, ndim, rows, m, hfact, h):
    """f(h) = m (hfact/h)^nu - sum_b m_b W(r, h) - m W(0, h), (N,)."""
    w_self = kernel.value(jnp.zeros_like(h), h, ndim)
    rho_sum = m * w_self + rows.sum(lambda r, hh: kernel.value(r, hh, ndim), h)
    return m * (hfact / h) ** ndim - rho_sum


def _residual_dh(kernel, ndim, rows, m, hfact, h):
    """df/dh, (N,) (f_a depends on h_a only)."""
    dw_self = kernel.dh(jnp.zeros_like(h), h, ndim)
    drho = m * dw_self + rows.sum(lambda r, hh: kernel.dh(r, hh, ndim), h)
    return -ndim * m * (hfact / h) ** ndim / h - drho


def solve_smoothing_length(kernel: AbstractKernel, ndim: int, tolerance: float,
                           max_iterations: int, r, m: Array, m_b, hfact: Array, h0: Array,
                           h_upper: Array, rows=LOCAL):
    """Solve for h by Newton-Raphson on f(h) = m (hfact/h)^nu - rho_sum(h) (positive below
    the root, negative above it). Where f' >= 0 (Newton not safe) the step is x1.2 or x0.8
    toward the root by the sign of f; every step is damped to [0.7 h, 1.3 h] and clamped to
    ``h_upper``.

    Args:
        kernel, ndim, tolerance, max_iterations: static settings.
        r: pair separations (N, K) from the neighbour list, or a `PairRows` (main and tail
            rows; ``m_b`` is then ignored).
        m: masses (N,); m_b: neighbour masses (N, K), zero for padding.
        hfact: scalar.
        h0: initial guess (N,).
        h_upper: largest h the neighbour list is valid for (N,); steps are clamped to it.
        rows: which rows count in the stopping rule and the flags (`jspmhd._halo`; static,
            default all: a device of a decomposition stops when every device's own rows
            have converged, so that all take the same iterations as one device would).

    Returns:
        (h (N,), info (3,)): info = (iterations, bound on the max relative error of h left
        after the last step (its change, or _QUADRATIC change^2 where Newton converges
        quadratically),
        1.0 if some h sits at ``h_upper`` (h outgrew the list: it overflows) else 0.0).
    """
    return _solve(kernel, ndim, tolerance, max_iterations, rows, _rows(r, m_b), m, hfact, h0,
                  h_upper)


# the convergence-rate bound of the stopping rule in `_solve` (measured ~1.5 on shocked
# Orszag-Tang states; a step that does not shrink that fast is not taken as quadratic)
_QUADRATIC = 10.0


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3, 4))
def _solve(kernel, ndim, tolerance, max_iterations, own, rows, m, hfact, h0, h_upper):
    h0 = jnp.minimum(h0, h_upper)

    def step(h):
        f = _residual(kernel, ndim, rows, m, hfact, h)
        df = _residual_dh(kernel, ndim, rows, m, hfact, h)
        safe = jnp.where(df < 0, df, -1.0)
        # f' >= 0: not Newton-safe; a step toward the root instead (f > 0 below it: grow,
        # f < 0 above it: shrink; growing there too left clumped particles of a random
        # distribution cycling without converging)
        toward = jnp.where(f > 0, 1.2 * h, 0.8 * h)
        h_new = jnp.where(df < 0, h - f / safe, toward)
        h_new = jnp.clip(h_new, 0.7 * h, 1.3 * h)  # damp wild steps
        h_new = jnp.minimum(h_new, h_upper)
        return h_new

    def cond(state):
        _, _, it, error = state
        return (it < max_iterations) & (error > tolerance)

    def body(state):
        h, previous, it, _ = state
        h_new = step(h)
        change = jnp.abs(h_new - h) / h
        # Newton converges quadratically: where this step's change is at most
        # _QUADRATIC times the square of the last one, the error left after it is at most
        # _QUADRATIC change^2 (no confirming iteration needed); elsewhere it is bounded by the
        # change itself, as for any contracting iteration
        quadratic = change <= _QUADRATIC * previous**2
        error = own.max(jnp.where(quadratic, _QUADRATIC * change**2, change)).astype(h.dtype)
        return h_new, change, it + 1, error

    init = (h0, jnp.zeros_like(h0), jnp.asarray(0), jnp.asarray(jnp.inf, dtype=h0.dtype))
    h, _, it, change = jax.lax.while_loop(cond, body, init)
    at_upper = own.max((h >= h_upper * (1.0 - 1e-12)).astype(h.dtype)) > 0
    info = jnp.stack(
        [it.astype(h.dtype), change.astype(h.dtype), at_upper.astype(h.dtype)]
    )
    return h, info


@_solve.defjvp
def _solve_jvp(kernel, ndim, tolerance, max_iterations, own, primals, tangents):
    rows, m, hfact, h0, h_upper = primals
    drows, dm, dhfact, _, _ = tangents
    h, info = _solve(kernel, ndim, tolerance, max_iterations, own, rows, m, hfact, h0,
                     h_upper)
    dfdh = _residual_dh(kernel, ndim, rows, m, hfact, h)
    _, df = jax.jvp(lambda rows_, m_, hf_: _residual(kernel, ndim, rows_, m_, hf_, h),
                    (rows, m, hfact), (drows, dm, dhfact))
    dh = -df / dfdh
    return (h, info), (dh, jnp.zeros_like(info))


def density_sum(kernel, ndim, r, m, m_b, h):
    """rho_a = sum_b m_b W(r_ab, h_a) including self (eq. 12), (N,). r, m_b as in
    `solve_smoothing_length`."""
    w_self = kernel.value(jnp.zeros_like(h), h, ndim)
    return m * w_self + _rows(r, m_b).sum(lambda rr, hh: kernel.value(rr, hh, ndim), h)


class DensityResult(eqx.Module):
    """Attributes: h, rho, omega (grad-h factor), all (N,); info (3,) from the solve."""

    h: Array
    rho: Array
    omega: Array
    info: Array


def density(kernel, ndim, r, m, m_b, hfact, h0, h_upper, *, tolerance, max_iterations,
            own=LOCAL):
    """Solve h, then rho (eq. 12) and Omega_a = 1 + h_a/(nu rho_a) sum_b m_b dW_ab/dh_a.

    Args: as `solve_smoothing_length` (r an (N, K) array or a `PairRows`; ``own`` its
    ``rows``). Returns: `DensityResult`.
    """
    rows = _rows(r, m_b)
    h, info = solve_smoothing_length(
        kernel, ndim, tolerance, max_iterations, rows, m, None, hfact, h0, h_upper, own
    )
    rho = density_sum(kernel, ndim, rows, m, None, h)
    dw_self = kernel.dh(jnp.zeros_like(h), h, ndim)
    drho_dh = m * dw_self + rows.sum(lambda rr, hh: kernel.dh(rr, hh, ndim), h)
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
    return pairs, m_b, _density_with(config, PairRows.dense(pairs.r, m_b), m, h0, skin)


def _density_with(config, rows: PairRows, m: Array, h0: Array, skin,
                  own=LOCAL) -> DensityResult:
    """`density` with the config's kernel, hfact and iteration settings (the tolerance at the
    precision of the rows), looking for h below ``h0 (1 + skin)``."""
    return density(config.kernel, config.box.ndim, rows, m, None, config.hfact, h0,
                   h0 * (1.0 + skin), tolerance=tolerance_for(config.density_tolerance,
                                                              rows.r.dtype),
                   max_iterations=config.max_density_iterations, own=own)


def unconverged(config, info: Array, overflow) -> Array:
    """True where an h solve (its ``info``) stopped above its tolerance on a list that did not
    overflow (an overflowed list is re-sized and the solve redone, not an error)."""
    return (info[1] > tolerance_for(config.density_tolerance, info.dtype)) & ~overflow


def density_on_rows(x: Array, m: Array, nlist, h0: Array, config, *, skin=None, own=LOCAL):
    """The h/rho solve of positions on a `jspmhd.neighbours.NeighbourList`, main and tail rows
    (no pair is evaluated for the padding of the narrower main rows).

    Args: as `density_on_list`, with the list instead of its indices; ``own``: the rows
        that count in the stopping rule (`solve_smoothing_length`'s ``rows``).

    Returns: the `DensityResult`.
    """
    skin = config.neighbours.skin if skin is None else skin
    main = pair_geometry(x, nlist.idx, config.box)
    r_t, mb_t = jnp.zeros((0, 0), x.dtype), jnp.zeros((0, 0), m.dtype)
    if nlist.tail_ids.shape[0]:
        n = x.shape[0]
        tail = block_pairs(x[jnp.minimum(nlist.tail_ids, n - 1)], x, nlist.tail_idx, config.box)
        r_t, mb_t = tail.r, jnp.where(tail.mask, gather(m, nlist.tail_idx), 0.0)
    rows = PairRows(r=main.r, m_b=jnp.where(main.mask, gather(m, nlist.idx), 0.0), tail_r=r_t,
                    tail_m_b=mb_t, tail_ids=nlist.tail_ids, tail_slot=nlist.tail_slot())
    return _density_with(config, rows, m, h0, skin, own)
