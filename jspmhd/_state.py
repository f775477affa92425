"""Particle state and simulation box (pytrees)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._host import is_traced, to_device, zeros

__all__ = ["Box", "Particles", "astype"]


def _bound(value) -> Array:
    """A box bound as a float array (ndim,): numpy for a host value (eager jax.numpy would
    compile each conversion), jax.numpy for a traced one."""
    if is_traced(value):
        return jnp.atleast_1d(jnp.asarray(value, dtype=float))
    return to_device(np.atleast_1d(np.asarray(value, dtype=float)))


class Box(eqx.Module):
    """Axis-aligned simulation box.

    Attributes:
        lower: lower bounds, shape (ndim,).
        upper: upper bounds, shape (ndim,).
        periodic: one flag per axis (static); non-periodic axes are open.
    """

    lower: Array
    upper: Array
    periodic: tuple[bool, ...] = eqx.field(static=True)

    def __init__(self, lower, upper, periodic=True):
        lower, upper = _bound(lower), _bound(upper)
        if lower.shape != upper.shape or lower.ndim != 1 or lower.shape[0] not in (1, 2, 3):
            raise ValueError(
                f"box: lower and upper must have the same shape (ndim,) with ndim in 1, 2, 3; "
                f"got {lower.shape} and {upper.shape}"
            )
        if isinstance(periodic, bool | np.bool_):
            periodic = (bool(periodic),) * lower.shape[0]
        periodic = tuple(bool(p) for p in periodic)
        if len(periodic) != lower.shape[0]:
            raise ValueError(f"box: periodic must have {lower.shape[0]} flags, got {len(periodic)}")
        if not is_traced(lower, upper) and np.any(
            np.asarray(upper) <= np.asarray(lower)
        ):
            raise ValueError(f"box: upper must exceed lower on every axis, got {lower} and {upper}")
        self.lower = lower
        self.upper = upper
        self.periodic = periodic

    @property
    def ndim(self) -> int:
        return len(self.periodic)

    @property
    def size(self) -> Array:
        """Edge lengths, shape (ndim,)."""
        if is_traced(self.lower, self.upper):
            return self.upper - self.lower
        # a concrete box (host code): the difference in numpy, no compiled subtraction
        return to_device(np.asarray(self.upper) - np.asarray(self.lower))

    @property
    def volume(self) -> Array:
        size = self.size
        return jnp.prod(size) if is_traced(size) else to_device(np.prod(np.asarray(size)))

    def check_support(self, radius: float) -> None:
        """Raise ValueError if a periodic axis is shorter than twice ``radius`` (the
        minimum image would be ambiguous)."""
        size = np.asarray(self.size)
        for axis, per in enumerate(self.periodic):
            if per and size[axis] <= 2.0 * radius:
                raise ValueError(
                    f"box: periodic axis {axis} has length {size[axis]:.4g}, not more than twice "
                    f"the kernel support {radius:.4g}; use more particles or a larger box"
                )

    def displacement(self, xa: Array, xb: Array) -> Array:
        """Minimum-image separation xa - xb on periodic axes; shapes broadcast, last axis ndim."""
        d = xa - xb
        L = self.size
        per = jnp.asarray(self.periodic)
        return jnp.where(per, d - L * jnp.round(d / L), d)

    def wrap(self, x: Array) -> Array:
        """Map positions (..., ndim) into [lower, upper) on periodic axes."""
        # host values (a setup's positions) in numpy, the same arithmetic: nothing compiled
        xp = jnp if is_traced(x, self.lower, self.upper) else np
        per = xp.asarray(self.periodic)
        lower, upper = xp.asarray(self.lower), xp.asarray(self.upper)
        x = xp.asarray(x)
        inside = (x >= lower) & (x < upper)
        wrapped = lower + xp.mod(x - lower, upper - lower)
        # positions already in the box are kept bit for bit (lower + mod(x - lower) moves
        # them by an ulp when lower != 0)
        out = xp.where(per & ~inside, wrapped, x)
        return out if xp is jnp else to_device(out)


class Particles(eqx.Module):
    """The SPMHD particle state, a pytree of fixed-shape arrays.

    Attributes:
        x: positions, (N, ndim).
        v: velocities, (N, 3).
        m: masses, (N,).
        Brho: the evolved magnetic variable B/rho, (N, 3).
        energy: the evolved energy variable, (N,): the total specific energy
            e = v^2/2 + u + B^2/(2 rho) or the specific internal energy u, depending on
            ``Config.energy_variable``.
        h: smoothing lengths, (N,).
        rho: densities, (N,) (consistent with ``h`` after a density solve).
        alpha: artificial-viscosity switch values, (N,).
        alpha_B: artificial-resistivity switch values, (N,).
        alpha_u: artificial-conductivity switch values, (N,).
        pressure: pressure from the equation of state, (N,) (a cache kept consistent with
            ``rho`` and ``u`` whenever the density is solved).
        fixed: boundary-particle mask (True: not evolved), (N,) bool.
        energy_variable: ``"total"`` or ``"thermal"`` (static): what ``energy`` holds.
        psi: the divergence-cleaning field divided by the cleaning speed, psi/c_h, (N,)
            (Tricco, Price & Bate 2016; evolved only with ``Config.cleaning="hyperbolic"``).
            Optional in the constructor: zeros if not given (states without cleaning, files
            written before it existed).
    """

    x: Array
    v: Array
    m: Array
    Brho: Array
    energy: Array
    h: Array
    rho: Array
    alpha: Array
    alpha_B: Array
    alpha_u: Array
    pressure: Array
    fixed: Array
    energy_variable: str = eqx.field(static=True, default="total")
    psi: Array = None

    def __init__(self, x, v, m, Brho, energy, h, rho, alpha, alpha_B, alpha_u, pressure, fixed,
                 energy_variable="total", psi=None):
        self.x, self.v, self.m, self.Brho, self.energy = x, v, m, Brho, energy
        self.h, self.rho, self.alpha, self.alpha_B, self.alpha_u = h, rho, alpha, alpha_B, alpha_u
        self.pressure, self.fixed, self.energy_variable = pressure, fixed, energy_variable
        if psi is None:  # no cleaning field given: zeros shaped and typed like rho
            if isinstance(rho, np.ndarray):
                psi = np.zeros(rho.shape, rho.dtype)
            elif isinstance(rho, jax.Array) and not is_traced(rho):
                psi = zeros(rho.shape, rho.dtype)  # (made on the host: nothing compiled)
            else:
                psi = jnp.zeros_like(rho)
        self.psi = psi

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def ndim(self) -> int:
        return self.x.shape[1]

    @property
    def B(self) -> Array:
        """Magnetic field B = rho (B/rho), (N, 3)."""
        return self.Brho * self.rho[:, None]

    @property
    def u(self) -> Array:
        """Specific internal energy, (N,)."""
        if self.energy_variable == "thermal":
            return self.energy
        B = self.B
        return (
            self.energy
            - 0.5 * jnp.sum(self.v**2, axis=-1)
            - 0.5 * jnp.sum(B**2, axis=-1) / self.rho
        )

    @property
    def P(self) -> Array:  # noqa: N802 - physics name
        """Pressure, (N,)."""
        return self.pressure


def astype(tree, dtype):
    """Cast every floating-point array leaf of a pytree (particles, config) to ``dtype``."""

    def cast(leaf):
        if isinstance(leaf, jax.Array | np.ndarray) and jnp.issubdtype(leaf.dtype, jnp.floating):
            return leaf.astype(dtype)
        return leaf

    return jax.tree.map(cast, tree)
