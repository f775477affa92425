"""Exact solution of ideal-MHD Riemann problems, in pure numpy.

Coplanar problems are solved here; non-coplanar ones (tangential fields or velocities not in
one plane) by the regular seven-wave solver of ``_riemann_noncoplanar``, which reuses the
wave curves below.

Units mu0 = 1 (magnetic pressure B^2/2), ideal gas with adiabatic index ``gamma``.

Method
------
The problem is rotated into the plane that holds the tangential fields, so that each state is
W = (rho, vx, vt, P, Bt) with a constant normal field Bx. Every wave family that moves to the left
is a curve of states reachable from its upstream (left) state; right-moving waves are obtained
from the same code through the mirror symmetry x -> -x, vx -> -vx, Bx -> -Bx of ideal MHD.

* Shocks use the exact Rankine-Hugoniot conditions. Slow and intermediate shocks are
  parametrised by the downstream tangential field Bt2, which turns the jump conditions into a
  quadratic in the compression (``_shock_roots``); fast shocks by their speed relative to the
  upstream flow (``_fast_shock_from_speed``, one bisection in the downstream volume).
* Rarefactions integrate the simple-wave equations dW/d ln|Bt| = r / r_Bt along the fast or slow
  eigenvector r (Stone et al. 2008, ApJS 178, 137, App. A) with classical RK4 on a uniform grid
  in ln|Bt| (step 5e-4, global error ~1e-13); states inside a fan are found by solving for the
  partial RK4 step at which the characteristic speed equals x/t.
* The four wave strengths (fast and slow on each side) are found by Newton's method (forward
  difference Jacobian, backtracking) on continuity of vx, vt, P and Bt at the contact.
* When Bt has opposite signs in the outer states, one slow family reverses it, as in the
  "non-regular" solution that shock-capturing schemes converge to (Brio & Wu 1988, J. Comput.
  Phys. 75, 400; Torrilhon 2003, J. Plasma Phys. 69, 253): a compound wave (an intermediate
  shock whose downstream flow is exactly slow-sonic, with a slow rarefaction attached), or else
  a single intermediate (2->3) shock, or a rotational discontinuity followed by a slow
  rarefaction. These solutions are not unique (Takahashi & Yamada, arXiv:1210.5584): for
  Brio-Wu a nearly Alfvenic intermediate shock also matches. The compound-wave solution is
  preferred, as it is the one numerical schemes produce; see ``_solve_mhd``.
* With Bx = 0 (or with Bt = 0 everywhere) only the two magnetosonic waves and the contact remain;
  the problem reduces to one scalar equation for the total pressure at the contact, solved as in
  Toro's exact hydrodynamic solver (Toro 2009, ch. 4), with Bt/rho frozen into the fluid.

Limits (NotImplementedError): Bx != 0 with the tangential field zero on exactly one side
(switch-on/switch-off waves; also with a tangential velocity out of the other side's plane);
Bx != 0 with Bt = 0 on both sides but a jump in vt, or with a hydrodynamic solution that is
not a valid MHD one; a Bt sign change that needs a rotational
discontinuity or intermediate shock followed by a slow shock (a non-unique continuum); a Bt
reversal between the slow waves when the outer states have the same sign (strong tangential
shear); composite waves of a non-convex fast or slow family (e.g. Ryu & Jones 1995 test 5b);
vacuum generation.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

__all__ = ["mhd_riemann", "mhd_riemann_structure"]

_KEYS = ("rho", "P", "vx", "vy", "vz", "Bx", "By", "Bz")
_OUT_KEYS = ("rho", "P", "vx", "vy", "vz", "Bx", "By", "Bz")

# Step in ln|Bt| of the RK4 rarefaction integrator: coarse while Newton iterates, fine for the
# final polish and for sampling (RK4 global error ~ C du^4).
_DU_COARSE = 1e-2
_DU_FINE = 5e-4
_FD_STEP = 1e-7
_MAX_STEP = 0.5  # largest Newton change of a wave strength (a logarithm)
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(48)


class _Infeasible(Exception):
    """A trial wave strength leaves the domain where its wave curve exists."""


class _PState(NamedTuple):
    """A state in the coplanar frame: tangential components along the plane's unit vector."""

    rho: float
    vx: float
    vt: float
    P: float
    Bt: float


def _mirror(s: _PState) -> _PState:
    """The mirror image x -> -x (vx -> -vx; Bx -> -Bx is applied by the caller)."""
    return _PState(s.rho, -s.vx, s.vt, s.P, s.Bt)


def _total_pressure(s: _PState) -> float:
    return s.P + 0.5 * s.Bt * s.Bt


# ---------------------------------------------------------------------------------------------
# Characteristic speeds
# ---------------------------------------------------------------------------------------------


def _fast_excess(a2, bx2, bt2):
    """cf^2 - bx^2 >= 0 without cancellation (scalars or arrays).

    cf^2 = [a^2 + b^2 + sqrt((a^2 + b^2)^2 - 4 a^2 bx^2)] / 2 (Stone et al. 2008, eq. A10), with
    the discriminant written as (a^2 - bx^2)^2 + bt^2 (2 (a^2 + bx^2) + bt^2).
    """
    d = a2 - bx2
    g = bt2 * (2.0 * (a2 + bx2) + bt2)
    root = (d * d + g) ** 0.5
    if np.ndim(d) == 0:
        return 0.5 * (bt2 + d + root) if d >= 0 else 0.5 * (bt2 + g / (root - d))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d >= 0, 0.5 * (bt2 + d + root), 0.5 * (bt2 + g / (root - d)))


def _wave_speeds(s: _PState, Bx: float, gamma: float) -> tuple[float, float, float]:
    """(c_slow, c_Alfven, c_fast) of a state; cs^2 = a^2 bx^2 / cf^2."""
    a2 = gamma * s.P / s.rho
    bx2 = Bx * Bx / s.rho
    cf2 = bx2 + _fast_excess(a2, bx2, s.Bt * s.Bt / s.rho)
    cs2 = a2 * bx2 / cf2 if cf2 > 0 else 0.0
    return math.sqrt(cs2), math.sqrt(bx2), math.sqrt(cf2)


# ---------------------------------------------------------------------------------------------
# Scalar root finding
# ---------------------------------------------------------------------------------------------


def _bisect(f: Callable[[float], float], lo: float, hi: float, f_lo: float) -> float:
    """Root of f in [lo, hi] (sign change assumed, f(lo) = f_lo) to machine precision."""
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        f_mid = f(mid)
        if f_mid == 0.0:
            return mid
        if (f_mid > 0) == (f_lo > 0):
            lo, f_lo = mid, f_mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# ---------------------------------------------------------------------------------------------
# Waves
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Wave:
    """One wave of the solution, in the frame where it was built.

    ``lo`` / ``hi`` are the speeds of its left / right edge (equal for a discontinuity),
    ``fan`` samples the interior of a rarefaction: fan(xi) -> (rho, vx, vt, P, Bt) arrays.
    ``checks`` lists (description, value) pairs that must be >= 0 for the wave to be admissible.
    """

    kind: str
    left: _PState
    right: _PState
    lo: float
    hi: float
    fan: Callable | None = None
    checks: tuple = ()


def _mirror_wave(w: _Wave) -> _Wave:
    """The mirror image of a left-moving wave: a right-moving wave."""
    fan = None
    if w.fan is not None:
        inner = w.fan

        def fan(xi, inner=inner):
            rho, vx, vt, P, Bt = inner(-np.asarray(xi))
            return rho, -vx, vt, P, Bt

    return replace(w, left=_mirror(w.right), right=_mirror(w.left), lo=-w.hi, hi=-w.lo, fan=fan)


def _shock_roots(pre: _PState, bt2: float, Bx: float, gamma: float) -> list[tuple]:
    """Compressive left-moving shocks from ``pre`` (upstream) to tangential field ``bt2``.

    Shock-frame jump conditions with mass flux m = rho w > 0, V = 1/rho (Jeffrey & Taniuti):
      (1) m [vt] = Bx [Bt],  (2) [m V Bt] = Bx [vt]  =>  m^2 = Bx^2 (Bt1 - Bt2) / (V1 Bt1 - V2 Bt2),
      (3) [P + Bt^2/2] = m^2 (V1 - V2),
      (4) [P V]/(gamma-1) + <P> [V] + [V] [Bt]^2 / 4 = 0   (MHD Hugoniot).
    With y = V1 - V2 = dB z (dB = Bt2 - Bt1), (1)-(4) give a2 z^2 + a1 z + a0 = 0 with the
    coefficients below. Returns (y, m^2, P2) for every root with 0 < y < V1, m^2 > 0, P2 > 0.
    """
    V1, P1, b, c = 1.0 / pre.rho, pre.P, pre.Bt, bt2
    dB = c - b
    if dB == 0.0:
        return []
    g = 1.0 / (gamma - 1.0)
    alpha = 0.5 * (gamma + 1.0) * g
    Q = P1 - 0.5 * dB * (b + c)
    K = alpha * Q + 0.5 * P1 + 0.25 * dB * dB
    a2 = alpha * Bx * Bx * dB - c * K
    a1 = V1 * (K - g * Bx * Bx - 0.5 * g * c * (b + c))
    a0 = 0.5 * g * V1 * V1 * (b + c)
    disc = a1 * a1 - 4.0 * a2 * a0
    if disc < 0.0:
        return []
    q = -0.5 * (a1 + math.copysign(math.sqrt(disc), a1))
    zs = []
    if q != 0.0:
        zs.append(a0 / q)
    if a2 != 0.0:
        zs.append(q / a2)
    out = []
    for z in zs:
        y = dB * z
        if not 0.0 < y < V1:
            continue
        m2 = -Bx * Bx * dB / (y * c - V1 * dB)
        P2 = Q + m2 * y
        if m2 > 0.0 and P2 > 0.0:
            out.append((y, m2, P2))
    return sorted(out)


def _shock_state(pre: _PState, bt2: float, y: float, m2: float, P2: float, Bx: float):
    """Downstream state and shock speed for a root of ``_shock_roots`` (left-moving, m > 0)."""
    m = math.sqrt(m2)
    V2 = 1.0 / pre.rho - y
    post = _PState(1.0 / V2, pre.vx - m * y, pre.vt + Bx * (bt2 - pre.Bt) / m, P2, bt2)
    return post, pre.vx - m / pre.rho


def _shock_type(pre: _PState, root: tuple, Bx: float) -> str:
    """Shock type from the Alfven Mach numbers m^2 V / Bx^2 up- and downstream of a root."""
    y, m2, _ = root
    V1 = 1.0 / pre.rho
    if m2 * (V1 - y) > Bx * Bx:
        return "fast_shock"
    if m2 * V1 < Bx * Bx:
        return "slow_shock"
    return "intermediate_shock"


def _shock(pre: _PState, bt2: float, kind: str, Bx: float, gamma: float) -> _Wave:
    """The fast, slow or intermediate left-moving shock from ``pre`` to tangential field bt2.

    The type follows from the Alfven Mach numbers (m^2 V vs Bx^2 upstream/downstream).
    """
    roots = [r for r in _shock_roots(pre, bt2, Bx, gamma) if _shock_type(pre, r, Bx) == kind]
    if not roots:
        raise _Infeasible(f"no {kind} to Bt = {bt2}")
    post, speed = _shock_state(pre, bt2, *roots[0], Bx)
    return _shock_wave(kind, pre, post, speed, Bx, gamma)


def _shock_wave(kind, pre, post, speed, Bx, gamma) -> _Wave:
    """Shock wave with its Lax conditions (normal speeds w relative to the shock) as checks."""
    w1, w2 = pre.vx - speed, post.vx - speed
    cs1, ca1, cf1 = _wave_speeds(pre, Bx, gamma)
    cs2, ca2, cf2 = _wave_speeds(post, Bx, gamma)
    if kind == "fast_shock":
        checks = (("w1 - cf1", w1 - cf1), ("w2 - cA2", w2 - ca2), ("cf2 - w2", cf2 - w2))
    elif kind == "slow_shock":
        checks = (("w1 - cs1", w1 - cs1), ("cA1 - w1", ca1 - w1), ("cs2 - w2", cs2 - w2))
    else:
        checks = (("w1 - cA1", w1 - ca1), ("cf1 - w1", cf1 - w1), ("w2 - cs2", w2 - cs2),
                  ("cA2 - w2", ca2 - w2))
    return _Wave(kind, pre, post, speed, speed, checks=checks)


def _rotational(pre: _PState, Bx: float) -> _Wave:
    """180-degree rotational discontinuity Bt -> -Bt moving left at vx - cA.

    Walen relation: [vt] = Bx [Bt] / m with m = sqrt(rho) |Bx|.
    """
    m = math.sqrt(pre.rho) * abs(Bx)
    post = pre._replace(vt=pre.vt - 2.0 * Bx * pre.Bt / m, Bt=-pre.Bt)
    speed = pre.vx - m / pre.rho
    return _Wave("rotational", pre, post, speed, speed)


# --- rarefactions ------------------------------------------------------------------------------


def _simple_wave_rates(y, Bt, Bx, gamma, fast):
    """d(rho, vx, vt, P)/d ln|Bt| along a left-moving fast or slow simple wave (lambda = vx - c).

    From the eigenvector with delta rho = 1 (linear_waves.md): delta vx = -c/rho, delta P = a^2,
    delta Bt = Bt c^2 / (rho (c^2 - bx^2)), delta vt = Bx delta Bt / (rho c), divided by
    delta Bt / Bt. For slow waves cs^2 - bx^2 = -bx^2 bt^2 / (cf^2 - bx^2) (product of the roots).
    Works on floats and on numpy arrays.
    """
    rho, _, _, P = y
    a2 = gamma * P / rho
    bx2 = Bx * Bx / rho
    bt2 = Bt * Bt / rho
    F = _fast_excess(a2, bx2, bt2)
    if fast:
        c2 = bx2 + F
        c = c2**0.5
        drho = rho * F / c2
        dvx = -F / c
    else:
        c2 = a2 * bx2 / (bx2 + F)
        c = c2**0.5
        drho = -rho * bx2 * bt2 / (F * c2)
        dvx = bx2 * bt2 / (F * c)
    return drho, dvx, Bx * Bt / (rho * c), a2 * drho


def _exp(u):
    return math.exp(u) if isinstance(u, float) else np.exp(u)


def _rk4_step(y, u, h, sign, Bx, gamma, fast):
    """One classical RK4 step of the simple-wave equations in u = ln|Bt| (Bt = sign e^u)."""

    def rates(yy, uu):
        return _simple_wave_rates(yy, sign * _exp(uu), Bx, gamma, fast)

    def shifted(k, f):
        return tuple(yi + f * ki for yi, ki in zip(y, k))

    k1 = rates(y, u)
    k2 = rates(shifted(k1, 0.5 * h), u + 0.5 * h)
    k3 = rates(shifted(k2, 0.5 * h), u + 0.5 * h)
    k4 = rates(shifted(k3, h), u + h)
    return tuple(
        yi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d) for yi, a, b, c, d in zip(y, k1, k2, k3, k4)
    )


def _integrate_simple_wave(y, u, h, n, sign, Bx, gamma, fast) -> list[tuple]:
    """n RK4 steps of ``_simple_wave_rates`` from (y, u); scalar fast path, returns all nodes.

    Same arithmetic as ``_rk4_step`` (which serves the vectorised sampling), inlined on floats.
    """
    bx2_rho = Bx * Bx
    sqrt, exp = math.sqrt, math.exp

    def rates(rho, P, u):
        bt = sign * exp(u)
        a2, bx2, bt2 = gamma * P / rho, bx2_rho / rho, bt * bt / rho
        d = a2 - bx2
        g = bt2 * (2.0 * (a2 + bx2) + bt2)
        root = sqrt(d * d + g)
        F = 0.5 * (bt2 + d + root) if d >= 0 else 0.5 * (bt2 + g / (root - d))
        if fast:
            c2 = bx2 + F
            c = sqrt(c2)
            drho, dvx = rho * F / c2, -F / c
        else:
            c2 = a2 * bx2 / (bx2 + F)
            c = sqrt(c2)
            drho, dvx = -rho * bx2 * bt2 / (F * c2), bx2 * bt2 / (F * c)
        return drho, dvx, Bx * bt / (rho * c), a2 * drho

    rho, vx, vt, P = y
    nodes = [y]
    h2, h6 = 0.5 * h, h / 6.0
    for k in range(n):
        uk = u + k * h
        r1, x1, t1, p1 = rates(rho, P, uk)
        r2, x2, t2, p2 = rates(rho + h2 * r1, P + h2 * p1, uk + h2)
        r3, x3, t3, p3 = rates(rho + h2 * r2, P + h2 * p2, uk + h2)
        r4, x4, t4, p4 = rates(rho + h * r3, P + h * p3, uk + h)
        rho += h6 * (r1 + 2.0 * (r2 + r3) + r4)
        vx += h6 * (x1 + 2.0 * (x2 + x3) + x4)
        vt += h6 * (t1 + 2.0 * (t2 + t3) + t4)
        P += h6 * (p1 + 2.0 * (p2 + p3) + p4)
        if not (rho > 0.0 and P > 0.0 and math.isfinite(vx)):
            raise _Infeasible("rarefaction reaches vacuum")
        nodes.append((rho, vx, vt, P))
    return nodes


def _char_speed(y, Bt, Bx, gamma, fast):
    """Left-moving characteristic speed vx - c_{f,s} of (rho, vx, vt, P) with field Bt."""
    rho, vx, _, P = y
    a2 = gamma * P / rho
    bx2 = Bx * Bx / rho
    F = _fast_excess(a2, bx2, Bt * Bt / rho)
    c2 = bx2 + F if fast else a2 * bx2 / (bx2 + F)
    return vx - c2**0.5


class _RarefactionFan:
    """A left-moving fast or slow rarefaction integrated from ``pre`` to tangential field bt2.

    Stores the RK4 nodes; ``__call__(xi)`` returns the state where the characteristic speed
    equals xi, by a regula-falsi solve for the partial RK4 step inside the bracketing interval.
    """

    def __init__(self, pre: _PState, bt2: float, fast: bool, Bx: float, gamma: float, du: float):
        if pre.Bt == 0.0 or bt2 == 0.0 or (pre.Bt > 0) != (bt2 > 0):
            raise _Infeasible("rarefaction cannot change the sign of Bt")
        self.pre, self.sign = pre, math.copysign(1.0, pre.Bt)
        self.fast, self.Bx, self.gamma = fast, Bx, gamma
        u0, u1 = math.log(abs(pre.Bt)), math.log(abs(bt2))
        n = max(8, math.ceil(abs(u1 - u0) / du))
        self.h = (u1 - u0) / n
        self.u = u0 + self.h * np.arange(n + 1)
        nodes = _integrate_simple_wave((pre.rho, pre.vx, pre.vt, pre.P), u0, self.h, n,
                                       self.sign, Bx, gamma, fast)
        self.nodes = np.array(nodes)
        self.post = _PState(*nodes[-1], bt2)
        bt_nodes = self.sign * np.exp(self.u)
        self.speeds = _char_speed(tuple(self.nodes.T), bt_nodes, Bx, gamma, fast)

    def wave(self) -> _Wave:
        """The rarefaction as a wave; admissible if the characteristic speed increases."""
        kind = "fast_rarefaction" if self.fast else "slow_rarefaction"
        rise = float(np.diff(self.speeds).min())
        checks = (("characteristic speed increase across the fan", rise),)
        return _Wave(kind, self.pre, self.post, float(self.speeds[0]), float(self.speeds[-1]),
                     fan=self, checks=checks)

    def __call__(self, xi):
        xi = np.clip(np.asarray(xi, dtype=float), self.speeds[0], self.speeds[-1])
        k = np.clip(np.searchsorted(self.speeds, xi) - 1, 0, len(self.speeds) - 2)
        y0 = tuple(self.nodes[k].T)
        u0 = self.u[k]
        args = (self.sign, self.Bx, self.gamma, self.fast)

        def residual(h):
            y = _rk4_step(y0, u0, h, *args)
            return _char_speed(y, self.sign * np.exp(u0 + h), self.Bx, self.gamma,
                               self.fast) - xi

        a, b = np.zeros_like(xi), np.full_like(xi, self.h)
        fa, fb = self.speeds[k] - xi, self.speeds[k + 1] - xi
        for _ in range(60):  # Illinois (modified regula falsi), vectorised
            with np.errstate(divide="ignore", invalid="ignore"):
                c = np.where(fb != fa, (a * fb - b * fa) / (fb - fa), a)
            fc = residual(c)
            same = np.sign(fc) == np.sign(fb)
            a, fa = np.where(same, a, b), np.where(same, 0.5 * fa, fb)
            b, fb = c, fc
            if np.all(np.abs(fc) <= 1e-15 * (1.0 + np.abs(xi))):
                break
        return (*_rk4_step(y0, u0, b, *args), self.sign * np.exp(u0 + b))


# --- wave families (left-moving; right-moving via _mirror) ------------------------------------


def _fast_shock_from_speed(pre: _PState, w1: float, Bx: float, gamma: float) -> _Wave:
    """Left-moving fast shock whose upstream normal speed relative to the shock is w1 > cf1.

    Parametrised by the mass flux m = rho1 w1 (monotone in strength, unbounded), unlike Bt2,
    which can fold on strong fast shocks in a low-beta gas. With D2 = m^2 V2 - Bx^2 the jump
    conditions give Bt2 = Bt1 (m^2 V1 - Bx^2) / D2, [P] = -m^2 [V] - [Bt^2]/2, and the Hugoniot
    divided by [V] (which removes the trivial root V2 = V1):
      g(V2) = pi (alpha V2 - V1/2) + gamma P1/(gamma-1) + [Bt]^2/4 = 0,
      pi = [P]/[V] = -m^2 (1 - Bt1 (Bt1 + Bt2) / (2 D2)),  alpha = (gamma+1)/(2(gamma-1)),
    with g(V1) < 0 for w1 > cf1 and g > 0 at max(Bx^2/m^2, V1/(2 alpha)): bisection in V2.
    """
    V1, P1, b = 1.0 / pre.rho, pre.P, pre.Bt
    m2 = (pre.rho * w1) ** 2
    alpha = 0.5 * (gamma + 1.0) / (gamma - 1.0)

    def jumps(V2):
        d2 = m2 * V2 - Bx * Bx
        bt2 = b * (m2 * V1 - Bx * Bx) / d2
        pi = -m2 * (1.0 - b * (b + bt2) / (2.0 * d2))
        return bt2, pi

    def hugoniot(V2):
        bt2, pi = jumps(V2)
        return pi * (alpha * V2 - 0.5 * V1) + gamma * P1 / (gamma - 1.0) + 0.25 * (bt2 - b) ** 2

    lo = max(Bx * Bx / m2, 0.5 * V1 / alpha) * (1.0 + 1e-15)
    g_lo = hugoniot(lo)
    if not g_lo > 0.0 or not hugoniot(V1) < 0.0:
        raise _Infeasible("no fast shock with this speed")
    V2 = _bisect(hugoniot, lo, V1, g_lo)
    bt2, pi = jumps(V2)
    m = math.sqrt(m2)
    post = _PState(1.0 / V2, pre.vx + m * (V2 - V1), pre.vt + Bx * (bt2 - b) / m,
                   P1 + pi * (V2 - V1), bt2)
    speed = pre.vx - w1
    return _shock_wave("fast_shock", pre, post, speed, Bx, gamma)


def _magnetosonic_wave(pre, q, fast, Bx, gamma, du) -> list[_Wave]:
    """Fast or slow wave of strength q (q = 0: no wave).

    fast: q > 0 shock with upstream speed w1 = cf1 exp(q); q < 0 rarefaction to Bt1 exp(q).
    slow: q < 0 shock to Bt2 = Bt1 exp(q) (q -> -inf: switch-off); q > 0 rarefaction to
    Bt1 exp(q).
    """
    if q == 0.0:
        return []
    if fast and q > 0.0:
        return [_fast_shock_from_speed(pre, _wave_speeds(pre, Bx, gamma)[2] * math.exp(q), Bx,
                                       gamma)]
    bt2 = pre.Bt * math.exp(q)
    if not fast and q < 0.0:
        return [_shock(pre, bt2, "slow_shock", Bx, gamma)]
    return [_RarefactionFan(pre, bt2, fast, Bx, gamma, du).wave()]


def _sonic_intermediate_bt(pre: _PState, Bx: float, gamma: float) -> float:
    """Downstream Bt of the intermediate shock from ``pre`` whose downstream flow is slow-sonic.

    Along the 2->3 branch (Bt2 from -Bt1, a rotational discontinuity, towards 0) the downstream
    normal speed w2 falls from cA2 to cs2; the compound wave starts where w2 = cs2.
    """
    b = pre.Bt

    def sonic_excess(c):  # w2 - cs2 behind the intermediate shock to Bt2 = c
        shock = _shock(pre, c, "intermediate_shock", Bx, gamma)
        return (shock.right.vx - shock.lo) - _wave_speeds(shock.right, Bx, gamma)[0]

    n = 256
    prev_c, prev_f = -b, 1.0
    for k in range(1, n):
        c = -b * (1.0 - k / n)
        try:
            f = sonic_excess(c)
        except _Infeasible:
            break
        if f <= 0.0:
            return _bisect(sonic_excess, prev_c, c, prev_f) if f < 0 else c
        prev_c, prev_f = c, f
    raise _Infeasible("the intermediate-shock branch has no slow-sonic point")


def _sign_change_wave(pre, q, branch, Bx, gamma, du, sonic_bt) -> list[_Wave]:
    """Slow family that reverses Bt (the non-regular coplanar solution, Torrilhon 2003).

    branch "intermediate": q <= 0: rotational discontinuity, then a slow rarefaction to
        Bt2 = -Bt1 exp(-q); 0 < q <= 1: intermediate (2->3) shock to
        Bt2 = -Bt1 + q (Bt_sonic + Bt1), from the Alfvenic limit to the slow-sonic one.
    branch "compound": q >= 0: the slow-sonic intermediate shock followed by the attached slow
        rarefaction to Bt2 = Bt_sonic exp(q) (Brio & Wu 1988 compound wave).
    """
    if branch == "intermediate":
        if q <= 0.0:
            rot = _rotational(pre, Bx)
            return [rot, *_magnetosonic_wave(rot.right, -q, False, Bx, gamma, du)]
        if q > 1.0:
            raise _Infeasible("beyond the slow-sonic intermediate shock")
        b = pre.Bt
        return [_shock(pre, -b + q * (sonic_bt() + b), "intermediate_shock", Bx, gamma)]
    if q < 0.0:
        raise _Infeasible("a compound wave needs a rarefaction behind its shock")
    shock = _shock(pre, sonic_bt(), "intermediate_shock", Bx, gamma)
    mid = shock.right
    if q == 0.0:
        return [shock]
    fan = _RarefactionFan(mid, mid.Bt * math.exp(q), False, Bx, gamma, du)
    return [shock, fan.wave()]


def _left_side(pre, q_fast, q_slow, branch, Bx, gamma, du) -> list[_Wave]:
    """Waves of the left fast and slow families; the last wave ends at the contact.

    ``branch`` is "regular" (slow shock/rarefaction) or a sign-changing slow family
    ("intermediate" or "compound", see ``_sign_change_wave``).
    """
    waves = _magnetosonic_wave(pre, q_fast, True, Bx, gamma, du)
    mid = waves[-1].right if waves else pre
    if branch == "regular":
        return waves + _magnetosonic_wave(mid, q_slow, False, Bx, gamma, du)
    cache: list[float] = []

    def sonic_bt():
        if not cache:
            cache.append(_sonic_intermediate_bt(mid, Bx, gamma))
        return cache[0]

    return waves + _sign_change_wave(mid, q_slow, branch, Bx, gamma, du, sonic_bt)


def _right_side(pre, q_fast, q_slow, branch, Bx, gamma, du) -> list[_Wave]:
    """Right-moving waves (outermost last), built as mirror images of left-moving ones."""
    waves = _left_side(_mirror(pre), q_fast, q_slow, branch, -Bx, gamma, du)
    return [_mirror_wave(w) for w in waves]


# ---------------------------------------------------------------------------------------------
# Newton solve for the wave strengths (Bx != 0, Bt != 0 on both sides)
# ---------------------------------------------------------------------------------------------


def _mhd_waves(L, R, p, branches, Bx, gamma, du):
    """Waves for strengths p = (q_fastL, q_slowL, q_slowR, q_fastR): (left side, right side),
    each ordered left to right."""
    left = _left_side(L, p[0], p[1], branches[0], Bx, gamma, du)
    right = _right_side(R, p[3], p[2], branches[1], Bx, gamma, du)
    return left, right[::-1]


def _contact_mismatch(L, R, p, branches, Bx, gamma, du) -> np.ndarray:
    """Jumps of (vx, vt, P, Bt) across the contact; zero for the solution (Bx != 0)."""
    try:
        left, right = _mhd_waves(L, R, p, branches, Bx, gamma, du)
    except (ArithmeticError, ValueError) as exc:  # overflow, sqrt of a negative: no state
        raise _Infeasible("the wave strengths give no physical state") from exc
    a = left[-1].right if left else L
    b = right[0].left if right else R
    return np.array([a.vx - b.vx, a.vt - b.vt, a.P - b.P, a.Bt - b.Bt])


def _newton(residual, p0, tol=1e-13, max_iter=60):
    """Damped Newton with a forward-difference Jacobian; returns (p, Jacobian)."""
    p = np.array(p0, dtype=float)
    r = residual(p)
    jac = None
    for _ in range(max_iter):
        norm = np.linalg.norm(r)
        if norm < tol:
            return p, jac
        jac = _fd_jacobian(residual, p, r)
        try:
            step = np.linalg.solve(jac, -r)
        except np.linalg.LinAlgError as exc:
            raise _Infeasible("singular Jacobian") from exc
        lam = min(1.0, _MAX_STEP / np.max(np.abs(step)))
        while lam > 1e-4:
            trial = p + lam * step
            try:
                r_trial = residual(trial)
            except _Infeasible:
                lam *= 0.5
                continue
            if np.linalg.norm(r_trial) < (1.0 - 1e-4 * lam) * norm:
                break
            lam *= 0.5
        else:
            raise _Infeasible("Newton line search failed")
        p, r = trial, r_trial
    raise _Infeasible(f"Newton did not converge (residual {np.linalg.norm(r):.2e})")


def _fd_jacobian(residual, p, r):
    """Forward differences (backward where the forward point is infeasible)."""
    jac = np.empty((len(r), len(p)))
    for j in range(len(p)):
        dp = np.zeros_like(p)
        dp[j] = _FD_STEP * (1.0 + abs(p[j]))
        try:
            jac[:, j] = (residual(p + dp) - r) / dp[j]
        except _Infeasible:
            jac[:, j] = (r - residual(p - dp)) / dp[j]
    return jac


def _polish(residual, p, jac, tol=2e-15, max_iter=8):
    """Chord iterations on the fine-grid residual, reusing the coarse Jacobian."""
    r = residual(p)
    for _ in range(max_iter):
        if np.max(np.abs(r)) < tol:
            break
        p_new = p - np.linalg.solve(jac, r)
        r_new = residual(p_new)
        if np.max(np.abs(r_new)) >= np.max(np.abs(r)):
            break
        p, r = p_new, r_new
    return p


def _solve_mhd(L, R, Bx, gamma):
    """Wave list of the coplanar problem with Bx != 0 and Bt != 0 on both sides.

    If Bt keeps its sign the regular solution is returned. Otherwise one slow family must
    reverse Bt. The coplanar non-regular solution is then not unique (Takahashi & Yamada,
    arXiv:1210.5584): for Brio-Wu both a weak, nearly Alfvenic 2->3 intermediate shock and the
    compound wave match the contact conditions. Following what shock-capturing
    schemes converge to (Brio & Wu 1988; Torrilhon 2003), a compound-wave solution is
    preferred; an intermediate-shock (or rotational + slow rarefaction) solution is returned
    only when no compound one exists. So even data that are an exact 180-degree rotational
    discontinuity give a compound wave (with weak fast and slow waves) when one exists.
    If both slow families admit the sign change, NotImplementedError is raised.
    """
    if (L.Bt > 0) == (R.Bt > 0):
        candidates = [[("regular", "regular")]]
    else:
        candidates = [
            [("compound", "regular"), ("regular", "compound")],
            [("intermediate", "regular"), ("regular", "intermediate")],
        ]
    failures = []
    for group in candidates:
        found = []
        for branches in group:
            try:
                waves = _solve_mhd_config(L, R, Bx, gamma, branches)
            except _Infeasible as exc:
                failures.append(f"{'/'.join(branches)}: {exc}")
                continue
            bad = _inadmissible(waves)
            if bad:
                failures.append(f"{'/'.join(branches)}: {bad}")
            else:
                found.append(waves)
        if len(found) > 1:
            raise NotImplementedError(
                "mhd_riemann: the Bt sign change fits in the left and in the right slow "
                "family; the non-regular solution is ambiguous for these states"
            )
        if found:
            return found[0]
    raise NotImplementedError(
        "mhd_riemann: no admissible coplanar solution in the supported wave families. Not "
        "supported: a Bt sign change that needs a rotational discontinuity or intermediate "
        "shock followed by a slow shock (such solutions form a non-unique continuum), and "
        "composite waves of a non-convex fast or slow family. Details: " + "; ".join(failures)
    )


def _solve_mhd_config(L, R, Bx, gamma, branches):
    """Newton on the coarse grid, chord polish on the fine grid; waves incl. the contact."""

    def coarse(p):
        return _contact_mismatch(L, R, p, branches, Bx, gamma, _DU_COARSE)

    def fine(p):
        return _contact_mismatch(L, R, p, branches, Bx, gamma, _DU_FINE)

    start = np.zeros(4)
    start[1] = 0.5 if branches[0] == "compound" else 0.0
    start[2] = 0.5 if branches[1] == "compound" else 0.0
    p, jac = _newton(coarse, start, tol=1e-11)
    if jac is not None:
        p = _polish(fine, p, jac)
    err = np.max(np.abs(fine(p)))
    if err > 1e-10:
        raise _Infeasible(f"contact mismatch {err:.1e}")
    left, right = _mhd_waves(L, R, p, branches, Bx, gamma, _DU_FINE)
    return [*left, _contact(left[-1].right if left else L, right[0].left if right else R),
            *right]


def _contact(a: _PState, b: _PState) -> _Wave:
    """Contact (tangential, if Bx = 0) discontinuity between a and b, moving at vx."""
    speed = 0.5 * (a.vx + b.vx)
    return _Wave("contact", a, b, speed, speed)


def _inadmissible(waves: list[_Wave]) -> str:
    """First violated admissibility condition (Lax conditions, wave ordering), '' if none."""
    tol = 1e-9
    for w in waves:
        for what, value in w.checks:
            if value < -tol:
                return f"{w.kind}: {what} = {value:.3e} < 0"
    for w0, w1 in zip(waves, waves[1:]):
        if w1.lo < w0.hi - tol:
            return f"{w1.kind} (speed {w1.lo:.6g}) overtakes {w0.kind} (speed {w0.hi:.6g})"
    return ""


# ---------------------------------------------------------------------------------------------
# Magnetosonic-only problems (Bx = 0, or Bt = 0 everywhere): scalar solve for P_total*
# ---------------------------------------------------------------------------------------------


def _isentrope_fast_speed(s: _PState, log_x, gamma):
    """Fast speed cf = sqrt((gamma P + Bt^2)/rho) at rho = rho1 e^{log_x} on the isentrope of s
    (P ~ rho^gamma, Bt ~ rho: frozen-in field with Bx = 0 or Bt = 0)."""
    x = np.exp(log_x)
    return np.sqrt((gamma * s.P * x**gamma + s.Bt * s.Bt * x * x) / (s.rho * x))


def _isentrope_velocity(s: _PState, log_x, gamma):
    """vx behind a left-moving rarefaction to rho1 e^{log_x}: vx1 + int_{rho}^{rho1} cf dln rho
    (48-point Gauss-Legendre; the integrand is smooth in ln rho)."""
    log_x = np.asarray(log_x, dtype=float)
    half = -0.5 * log_x
    nodes = -half[..., None] * (_GAUSS_X + 1.0)  # in [log_x, 0]
    integral = half * np.sum(_GAUSS_W * _isentrope_fast_speed(s, nodes, gamma), axis=-1)
    return s.vx + integral


class _IsentropeFan:
    """Left-moving rarefaction with Bt/rho frozen; samples by bisection in ln rho."""

    def __init__(self, pre: _PState, log_x2: float, gamma: float):
        self.pre, self.log_x2, self.gamma = pre, log_x2, gamma

    def state(self, log_x):
        s, g = self.pre, self.gamma
        x = np.exp(log_x)
        vx = _isentrope_velocity(s, log_x, g)
        return s.rho * x, vx, np.full_like(x, s.vt), s.P * x**g, s.Bt * x

    def speed(self, log_x):
        return _isentrope_velocity(self.pre, log_x, self.gamma) - _isentrope_fast_speed(
            self.pre, log_x, self.gamma
        )

    def __call__(self, xi):
        xi = np.asarray(xi, dtype=float)
        lo = np.full_like(xi, self.log_x2)  # tail: fastest characteristic
        hi = np.zeros_like(xi)
        for _ in range(64):
            mid = 0.5 * (lo + hi)
            faster = self.speed(mid) > xi
            lo, hi = np.where(faster, mid, lo), np.where(faster, hi, mid)
        return self.state(0.5 * (lo + hi))


def _fast_only_wave(pre: _PState, pt_star: float, gamma: float):
    """Left-moving magnetosonic wave (Bx = 0 or Bt = 0) to total pressure pt_star.

    Shock: Bt2 = Bt1 X, P2 = pt* - Bt2^2/2 and the Hugoniot (4) fix the compression X = rho2/rho1;
    m^2 = [P_total] / (V1 - V2). Rarefaction: isentropic with Bt ~ rho. Returns (wave, post).
    """
    V1, P1, b = 1.0 / pre.rho, pre.P, pre.Bt
    pt1 = _total_pressure(pre)
    if pt_star > pt1:

        def hugoniot(X):
            V2, bt2 = V1 / X, b * X
            P2 = pt_star - 0.5 * bt2 * bt2
            return ((P2 * V2 - P1 * V1) / (gamma - 1.0) + 0.5 * (P1 + P2) * (V2 - V1)
                    + 0.25 * (V2 - V1) * (bt2 - b) ** 2)

        x_max = (gamma + 1.0) / (gamma - 1.0)
        if b != 0.0:
            x_max = min(x_max, math.sqrt(2.0 * pt_star) / abs(b))
        X = _bisect(hugoniot, 1.0, x_max, hugoniot(1.0))
        y = V1 - V1 / X
        m = math.sqrt((pt_star - pt1) / y)
        post = _PState(pre.rho * X, pre.vx - m * y, pre.vt, pt_star - 0.5 * (b * X) ** 2, b * X)
        speed = pre.vx - m * V1
        return _Wave("shock", pre, post, speed, speed), post
    if pt_star == pt1:
        return None, pre

    def excess(log_x):
        x = math.exp(log_x)
        return P1 * x**gamma + 0.5 * (b * x) ** 2 - pt_star

    lo = -1.0
    while excess(lo) > 0.0:
        lo *= 2.0
        if lo < -700.0:
            raise NotImplementedError("mhd_riemann: vacuum state, not supported")
    log_x2 = _bisect(excess, lo, 0.0, excess(lo))
    fan = _IsentropeFan(pre, log_x2, gamma)
    post = _PState(*(float(v) for v in fan.state(np.float64(log_x2))))
    head = float(fan.speed(np.float64(0.0)))
    tail = float(fan.speed(np.float64(log_x2)))
    return _Wave("rarefaction", pre, post, head, tail, fan=fan), post


def _solve_fast_only(L: _PState, R: _PState, Bx: float, gamma: float) -> list[_Wave]:
    """Two magnetosonic waves and a contact: solve vx*(left) = vx*(right) for P_total*."""

    def waves(pt):
        wl, sl = _fast_only_wave(L, pt, gamma)
        wr, sr = _fast_only_wave(_mirror(R), pt, gamma)
        return wl, sl, wr, _mirror(sr)

    def mismatch(pt):
        _, sl, _, sr = waves(pt)
        return sl.vx - sr.vx

    hi = max(_total_pressure(L), _total_pressure(R))
    while mismatch(hi) > 0.0:
        hi *= 2.0
    lo = min(_total_pressure(L), _total_pressure(R))
    while mismatch(lo) < 0.0:
        lo *= 0.5
        if lo < 1e-12 * hi:
            raise NotImplementedError("mhd_riemann: vacuum generated, not supported")
    pt = _bisect(mismatch, lo, hi, mismatch(lo))
    wl, sl, wr, sr = waves(pt)
    out = [] if wl is None else [_label_fast_only(wl, Bx, gamma)]
    out.append(_contact(sl, sr))
    if wr is not None:
        out.append(_mirror_wave(_label_fast_only(wr, -Bx, gamma)))
    return out


def _label_fast_only(w: _Wave, Bx: float, gamma: float) -> _Wave:
    """Name a left-moving magnetosonic-only wave: fast, or slow when a < cA (Bt = 0, Bx != 0).

    With Bx != 0 and Bt = 0 the hydrodynamic wave is an MHD wave only if it is a valid fast
    wave (a > cA throughout, shocks with w2 > cA2) or slow wave (a < cA, shocks with
    w1 < cA1); otherwise switch-on/off waves would form and NotImplementedError is raised.
    """
    if Bx == 0.0:
        return replace(w, kind=f"fast_{w.kind}")
    sound_faster = [gamma * s.P > Bx * Bx for s in (w.left, w.right)]
    if sound_faster[0] != sound_faster[1]:
        raise NotImplementedError(
            "mhd_riemann: Bt = 0 and the sound speed crosses the Alfven speed inside a wave "
            "(switch-on/off regime), not supported"
        )
    family = "fast" if sound_faster[0] else "slow"
    if w.kind == "shock":
        w1, w2 = w.left.vx - w.lo, w.right.vx - w.lo
        ca1, ca2 = (abs(Bx) / math.sqrt(s.rho) for s in (w.left, w.right))
        if (family == "fast" and w2 < ca2) or (family == "slow" and w1 > ca1):
            raise NotImplementedError(
                "mhd_riemann: Bt = 0 and the hydrodynamic shock crosses the Alfven speed "
                "(a switch-on shock would form), not supported"
            )
    return replace(w, kind=f"{family}_{w.kind}")


# ---------------------------------------------------------------------------------------------
# Input handling and the coplanar frame
# ---------------------------------------------------------------------------------------------


def _parse_state(state, name: str, Bx) -> dict[str, float]:
    """(rho, P, vx, vy, vz, Bx, By, Bz) from a sequence of 8 or a dict (vz, Bz default 0)."""
    if isinstance(state, Mapping):
        unknown = set(state) - set(_KEYS)
        if unknown:
            raise ValueError(f"mhd_riemann: unknown keys {sorted(unknown)} in the {name} state")
        out = {k: float(state.get(k, 0.0)) for k in _KEYS}
        for k in ("rho", "P"):
            if k not in state:
                raise ValueError(f"mhd_riemann: the {name} state needs {k}")
        if "Bx" not in state:
            if Bx is None:
                raise ValueError(f"mhd_riemann: Bx missing (give it in the {name} state or Bx=)")
            out["Bx"] = float(Bx)
    else:
        values = np.asarray(state, dtype=float).ravel()
        if values.size != 8:
            raise ValueError(
                f"mhd_riemann: the {name} state must be (rho, P, vx, vy, vz, Bx, By, Bz), "
                f"got {values.size} values"
            )
        out = dict(zip(_KEYS, (float(v) for v in values)))
    if Bx is not None and out["Bx"] != float(Bx):
        raise ValueError(f"mhd_riemann: Bx of the {name} state ({out['Bx']}) differs from Bx={Bx}")
    for k, v in out.items():
        if not math.isfinite(v):
            raise ValueError(f"mhd_riemann: {k} of the {name} state is not finite")
    if out["rho"] <= 0.0:
        raise ValueError(f"mhd_riemann: density rho of the {name} state must be > 0")
    if out["P"] <= 0.0:
        raise ValueError(f"mhd_riemann: pressure P of the {name} state must be > 0")
    return out


@dataclass(frozen=True)
class _Frame:
    """Tangential frame: unit vector e = (ey, ez) of the field plane; the velocity component
    v_perp along (-ez, ey) is uniform (B has no component there)."""

    ey: float
    ez: float
    v_perp: float

    @staticmethod
    def along(by: float, bz: float) -> _Frame:
        norm = math.hypot(by, bz)
        return _Frame(1.0, 0.0, 0.0) if norm == 0.0 else _Frame(by / norm, bz / norm, 0.0)

    def project(self, s: dict) -> tuple[_PState, float, float]:
        """Plane state and the out-of-plane (v_perp, B_perp) components of a full state."""
        vt = s["vy"] * self.ey + s["vz"] * self.ez
        bt = s["By"] * self.ey + s["Bz"] * self.ez
        v_perp = -s["vy"] * self.ez + s["vz"] * self.ey
        b_perp = -s["By"] * self.ez + s["Bz"] * self.ey
        return _PState(s["rho"], s["vx"], vt, s["P"], bt), v_perp, b_perp

    def full(self, rho, vx, vt, P, Bt, Bx) -> dict:
        """Full (rho, P, vx, vy, vz, Bx, By, Bz) from plane components (arrays or floats)."""
        return {
            "rho": rho, "P": P, "vx": vx,
            "vy": vt * self.ey - self.v_perp * self.ez,
            "vz": vt * self.ez + self.v_perp * self.ey,
            "Bx": Bx + 0.0 * rho,
            "By": Bt * self.ey,
            "Bz": Bt * self.ez,
        }


def _with_perp(frame: _Frame, s: dict) -> _Frame:
    """The frame with the out-of-plane velocity of state s (constant across the solution)."""
    return replace(frame, v_perp=frame.project(s)[1])


@dataclass
class _Solution:
    """Waves left to right (one of them the contact) and the tangential frame of each side;
    ``state_frames`` (non-coplanar solutions) gives the frame of each of the len(waves) + 1
    constant states instead."""

    waves: list[_Wave]
    frame_L: _Frame
    frame_R: _Frame
    Bx: float
    gamma: float
    state_frames: tuple[_Frame, ...] | None = None

    @property
    def contact_index(self) -> int:
        return next(i for i, w in enumerate(self.waves) if w.kind == "contact")

    def frames(self, i: int) -> tuple[_Frame, _Frame]:
        """Frames of the left and right state of wave i."""
        if self.state_frames is not None:
            return self.state_frames[i], self.state_frames[i + 1]
        c = self.contact_index
        return (self.frame_L if i <= c else self.frame_R), (self.frame_L if i < c
                                                             else self.frame_R)


def _check_states(sL: dict, sR: dict) -> float:
    if sL["Bx"] != sR["Bx"]:
        raise ValueError(
            f"mhd_riemann: Bx must be equal on both sides, got {sL['Bx']} and {sR['Bx']}"
        )
    return sL["Bx"]


def _solve(left, right, gamma, Bx) -> _Solution:
    """Parse the input and solve (cached: repeated calls with equal input are free)."""
    gamma = float(gamma)
    if not gamma > 1.0:
        raise ValueError(f"mhd_riemann: gamma must be > 1, got {gamma}")
    sL, sR = _parse_state(left, "left", Bx), _parse_state(right, "right", Bx)
    _check_states(sL, sR)
    return _solve_parsed(tuple(sL.values()), tuple(sR.values()), gamma)


@functools.lru_cache(maxsize=64)
def _solve_parsed(left: tuple, right: tuple, gamma: float) -> _Solution:
    """Solve for states given as values in _KEYS order."""
    sL, sR = dict(zip(_KEYS, left)), dict(zip(_KEYS, right))
    if sL["Bx"] == 0.0:
        return _solve_perpendicular(sL, sR, gamma)
    return _solve_oblique(sL, sR, gamma)


def _solve_perpendicular(sL: dict, sR: dict, gamma: float) -> _Solution:
    """Bx = 0: only |Bt| enters (as magnetic pressure), so each side keeps its own frame."""
    fL = _with_perp(_Frame.along(sL["By"], sL["Bz"]), sL)
    fR = _with_perp(_Frame.along(sR["By"], sR["Bz"]), sR)
    waves = _solve_fast_only(fL.project(sL)[0], fR.project(sR)[0], 0.0, gamma)
    return _Solution(waves, fL, fR, 0.0, gamma)


def _solve_oblique(sL: dict, sR: dict, gamma: float) -> _Solution:
    """Bx != 0: rotate into the common field plane, then solve the coplanar problem; states
    that are not coplanar go to the seven-wave solver (``_riemann_noncoplanar``)."""
    bx = sL["Bx"]
    try:
        frame, L, R = _coplanar_frame(sL, sR)
    except ValueError:
        if math.hypot(sL["By"], sL["Bz"]) > 0.0 and math.hypot(sR["By"], sR["Bz"]) > 0.0:
            from ._riemann_noncoplanar import solve_noncoplanar

            return solve_noncoplanar(sL, sR, gamma)
        raise NotImplementedError(
            "mhd_riemann: Bx != 0 with the tangential field zero on one side and a tangential "
            "velocity out of the other side's field plane (switch-on/off waves) is not "
            "supported"
        ) from None
    if L.Bt == 0.0 and R.Bt == 0.0:
        if L.vt != R.vt:
            raise NotImplementedError(
                "mhd_riemann: Bt = 0 on both sides with a jump in the tangential velocity "
                "needs switch-on waves, not supported"
            )
        waves = _solve_fast_only(L, R, bx, gamma)
    elif L.Bt == 0.0 or R.Bt == 0.0:
        raise NotImplementedError(
            "mhd_riemann: Bx != 0 with the tangential field zero on one side only "
            "(switch-on/switch-off waves) is not supported"
        )
    else:
        waves = _solve_mhd(L, R, bx, gamma)
    return _Solution(waves, frame, frame, bx, gamma)


def _coplanar_frame(sL: dict, sR: dict) -> tuple[_Frame, _PState, _PState]:
    """The frame of the tangential field and both states in it; ValueError if not coplanar."""
    btL, btR = math.hypot(sL["By"], sL["Bz"]), math.hypot(sR["By"], sR["Bz"])
    if btL > 0.0:
        frame = _Frame.along(sL["By"], sL["Bz"])
    elif btR > 0.0:
        frame = _Frame.along(sR["By"], sR["Bz"])
    else:  # no field plane: the tangential velocity jump (if any) defines it
        frame = _Frame.along(sR["vy"] - sL["vy"], sR["vz"] - sL["vz"])
    frame = _with_perp(frame, sL)
    L, vpL, bpL = frame.project(sL)
    R, vpR, bpR = frame.project(sR)
    if max(abs(bpL), abs(bpR)) > 1e-12 * max(btL, btR):
        raise ValueError(
            "mhd_riemann: the tangential fields By, Bz of the left and right states are not "
            "parallel or antiparallel: the problem is not coplanar"
        )
    if abs(vpL - vpR) > 1e-12 * (1.0 + abs(vpL) + abs(vpR)):
        raise ValueError(
            "mhd_riemann: the tangential velocities vy, vz differ out of the plane of the "
            "tangential field: the problem is not coplanar"
        )
    return frame, L, R


# ---------------------------------------------------------------------------------------------
# Public interface
# ---------------------------------------------------------------------------------------------


def _wave_names(waves: list[_Wave]) -> list[str]:
    """Names fastL, slowL, intL, rotL, contact, slowR, fastR ... in left-to-right order."""
    names, side = [], "L"
    for w in waves:
        if w.kind == "contact":
            names.append("contact")
            side = "R"
            continue
        family = {"intermediate_shock": "int", "rotational": "rot"}.get(
            w.kind, w.kind.split("_")[0]
        )
        names.append(f"{family}{side}")
    return names


def mhd_riemann_structure(left, right, gamma, *, Bx=None) -> dict:
    """Wave structure of the exact MHD Riemann solution (coplanar or not, module docstring).

    Args:
        left, right: the initial states, each a sequence (rho, P, vx, vy, vz, Bx, By, Bz) or a
            dict with those keys (vx, vy, vz, By, Bz default to 0; Bx may come from ``Bx``).
        gamma: adiabatic index (> 1).
        Bx: the normal field, if not given in the states (must agree with them if it is).

    Returns:
        dict with
          ``states``: the constant states from left to right, each a dict of floats
            (rho, P, vx, vy, vz, Bx, By, Bz) with a ``name``: "L", "1", "2", ..., "R". The state
            between an intermediate shock and its attached slow rarefaction (compound wave) is
            listed although it has zero width.
          ``waves``: one dict per wave, left to right: ``name`` (fastL, rotL, intL, slowL,
            contact, slowR, intR, rotR, fastR), ``kind`` (fast_shock, fast_rarefaction,
            slow_shock, slow_rarefaction, intermediate_shock, rotational, contact), ``side``
            ("L", "R" or "" for the contact), ``speeds`` (speeds of its left and right edge,
            equal for a discontinuity), ``left_state`` / ``right_state`` (indices into
            ``states``) and, for rotational discontinuities, ``angle``: the rotation of
            (By, Bz) from its left to its right state, radians in [-pi, pi].
          ``speeds``: flat dict name -> speed: ``<name>_head`` and ``<name>_tail`` for
            rarefactions (the head faces the undisturbed outer state), ``<name>_shock`` for
            shocks, ``rotL`` / ``rotR`` for rotational discontinuities and ``contact``.
            A wave is at x0 + speed * t.
          ``gamma``, ``Bx``.

    Raises:
        ValueError: invalid input (unequal Bx, rho <= 0, P <= 0).
        NotImplementedError: configurations outside the supported set (module docstring).
    """
    sol = _solve(left, right, gamma, Bx)
    states, waves, speeds = [], [], {}

    def add_state(s: _PState, frame: _Frame):
        values = {k: float(v) for k, v in frame.full(*s, sol.Bx).items()}
        states.append({"name": str(len(states)), **values})

    add_state(sol.waves[0].left, sol.frame_L)
    for i, (name, w) in enumerate(zip(_wave_names(sol.waves), sol.waves)):
        side = "" if w.kind == "contact" else name[-1]
        waves.append({"name": name, "kind": w.kind, "side": side, "speeds": (w.lo, w.hi),
                      "left_state": len(states) - 1, "right_state": len(states)})
        if w.fan is not None:
            head, tail = (w.lo, w.hi) if side == "L" else (w.hi, w.lo)
            speeds[f"{name}_head"], speeds[f"{name}_tail"] = head, tail
        elif w.kind in ("rotational", "contact"):
            speeds[name] = w.lo
        else:
            speeds[f"{name}_shock"] = w.lo
        add_state(w.right, sol.frames(i)[1])
    states[0]["name"], states[-1]["name"] = "L", "R"
    for w in waves:
        if w["kind"] == "rotational":
            a, b = states[w["left_state"]], states[w["right_state"]]
            turn = math.atan2(b["Bz"], b["By"]) - math.atan2(a["Bz"], a["By"])
            w["angle"] = math.remainder(turn, 2.0 * math.pi)
    return {"gamma": sol.gamma, "Bx": sol.Bx, "states": states, "waves": waves, "speeds": speeds}


def mhd_riemann(left, right, gamma, x, t, *, x0=0.0, Bx=None) -> dict[str, np.ndarray]:
    """Exact solution of an ideal-MHD Riemann problem at positions x and time t.

    Coplanar states (tangential fields parallel or antiparallel, tangential velocities in
    their plane) are solved with the compound-wave handling of the module docstring;
    non-coplanar ones (Bx != 0, By, Bz nonzero on both sides) get the regular seven-wave
    solution: fast, rotational, slow, contact, slow, rotational, fast.

    Args:
        left, right: initial states for x < x0 and x > x0, each a sequence
            (rho, P, vx, vy, vz, Bx, By, Bz) or a dict with those keys (vx, vy, vz, By, Bz
            default to 0; Bx may instead be passed as ``Bx``). Units mu0 = 1 (P_mag = B^2/2).
        gamma: adiabatic index (> 1).
        x: positions, array_like of any shape.
        t: time (>= 0); t = 0 returns the initial states.
        x0: position of the initial discontinuity.
        Bx: the normal field, if not given in the states.

    Returns:
        dict of float64 arrays with the shape of ``x``: rho, P, vx, vy, vz, Bx, By, Bz.
        At a discontinuity (x exactly at x0 + speed t) the state on its right is returned.

    Raises:
        ValueError: invalid input (unequal Bx, rho <= 0, P <= 0, t < 0).
        NotImplementedError: unsupported configurations (switch-on/off, vacuum; see the
            module docstring).
    """
    t = float(t)
    if t < 0.0:
        raise ValueError(f"mhd_riemann: time t must be >= 0, got {t}")
    x = np.asarray(x, dtype=float)
    if t == 0.0:
        if not float(gamma) > 1.0:
            raise ValueError(f"mhd_riemann: gamma must be > 1, got {gamma}")
        sL, sR = _parse_state(left, "left", Bx), _parse_state(right, "right", Bx)
        _check_states(sL, sR)
        return {k: np.where(x < x0, sL[k], sR[k]) for k in _OUT_KEYS}
    return _sample(_solve(left, right, gamma, Bx), (x - x0) / t)


def _sample(sol: _Solution, xi: np.ndarray) -> dict[str, np.ndarray]:
    """Evaluate the self-similar solution at xi = (x - x0)/t."""
    out = {k: np.empty(xi.shape) for k in _OUT_KEYS}
    todo = np.ones(xi.shape, dtype=bool)

    def fill(mask, frame, plane):
        if np.any(mask):
            for k, v in frame.full(*plane, sol.Bx).items():
                out[k][mask] = v

    for i, w in enumerate(sol.waves):
        frame_left = sol.frames(i)[0]
        mask = todo & (xi < w.lo)
        fill(mask, frame_left, w.left)
        todo &= ~mask
        if w.fan is not None:
            mask = todo & (xi < w.hi)
            if np.any(mask):
                fill(mask, frame_left, w.fan(xi[mask]))
            todo &= ~mask
    fill(todo, sol.frame_R, sol.waves[-1].right)
    return out
