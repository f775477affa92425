"""Smoothing kernels W(r, h) = sigma_nu w(r/h) / h^nu.

Every kernel is an equinox Module with no array fields; a user adds one by subclassing
`AbstractKernel` (defining `support`, `shape` and `shape_derivative`) and, for the CLI,
registering it with `register_kernel`.
"""

from __future__ import annotations

import abc
import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

__all__ = [
    "AbstractKernel",
    "CubicSpline",
    "QuinticSpline",
    "WendlandC4",
    "KERNELS",
    "register_kernel",
    "get_kernel",
]


@eqx.filter_jit
def _shape_on_host(kernel, q):
    """``kernel.shape(q)`` as one compiled program (for host-side sums over numpy arrays;
    eager jax.numpy would compile each operation)."""
    return kernel.shape(q)


@functools.cache
def _normalisation(kernel_cls: type, ndim: int) -> float:
    """sigma_nu = 1 / integral of w(|q|) d^nu q, by Gauss-Legendre on each unit interval
    (exact for piecewise polynomials of degree < 60)."""
    kernel = kernel_cls()
    nodes, weights = np.polynomial.legendre.leggauss(40)
    total = 0.0
    for k in range(int(np.ceil(kernel.support))):
        a, b = k, min(k + 1.0, kernel.support)
        q = 0.5 * (b - a) * nodes + 0.5 * (a + b)
        with jax.ensure_compile_time_eval():  # also when first called inside a trace
            wq = np.asarray(_shape_on_host(kernel, q), dtype=np.float64)
        surface = {1: 2.0, 2: 2.0 * np.pi * q, 3: 4.0 * np.pi * q**2}[ndim]
        total += 0.5 * (b - a) * np.sum(weights * wq * surface)
    return float(1.0 / total)  # a Python float: weakly typed, keeps float32 runs float32


class AbstractKernel(eqx.Module):
    """Base class of the SPH kernels.

    Subclasses set the class variable ``support`` (radius in units of h) and implement the
    dimensionless shape ``w(q)`` and its derivative ``dw/dq`` for ``0 <= q``; both must vanish
    for ``q >= support``. Normalisation in 1, 2 and 3D is computed from ``shape``.
    """

    support: ClassVar[float]
    default_hfact: ClassVar[float] = 1.2

    @abc.abstractmethod
    def shape(self, q: Array) -> Array:
        """Unnormalised kernel shape w(q), any shape."""

    @abc.abstractmethod
    def shape_derivative(self, q: Array) -> Array:
        """dw/dq, any shape."""

    def normalisation(self, ndim: int) -> float:
        """sigma_nu such that W integrates to 1 in ``ndim`` dimensions."""
        if ndim not in (1, 2, 3):
            raise ValueError(f"ndim must be 1, 2 or 3, got {ndim}")
        known = _NORMALISATIONS.get(type(self))
        return known[ndim - 1] if known is not None else _normalisation(type(self), ndim)

    def value(self, r: ArrayLike, h: ArrayLike, ndim: int) -> Array:
        """W(r, h), broadcasting r and h."""
        return self.normalisation(ndim) * self.shape(r / h) / h**ndim

    def gradient(self, r: ArrayLike, h: ArrayLike, ndim: int) -> Array:
        """F(r, h) = dW/dr (<= 0), broadcasting r and h; grad_a W_ab = F r_hat_ab."""
        return self.normalisation(ndim) * self.shape_derivative(r / h) / h ** (ndim + 1)

    def gradient_inverse(self, r: ArrayLike, inv_h: ArrayLike, ndim: int) -> Array:
        """F(r, h) from 1/h (multiplications only: the per-pair hot path)."""
        return self.normalisation(ndim) * self.shape_derivative(r * inv_h) * inv_h ** (ndim + 1)

    def dh(self, r: ArrayLike, h: ArrayLike, ndim: int) -> Array:
        """dW/dh = -(ndim w(q) + q w'(q)) sigma / h^(ndim+1), broadcasting r and h."""
        q = r / h
        return (
            -self.normalisation(ndim)
            * (ndim * self.shape(q) + q * self.shape_derivative(q))
            / h ** (ndim + 1)
        )


class CubicSpline(AbstractKernel):
    """M4 cubic spline (Monaghan 1992), support 2h."""

    support: ClassVar[float] = 2.0
    default_hfact: ClassVar[float] = 1.2

    def shape(self, q):
        q = jnp.abs(q)
        inner = 1.0 - 1.5 * q**2 + 0.75 * q**3
        outer = 0.25 * jnp.maximum(2.0 - q, 0.0) ** 3
        return jnp.where(q < 1.0, inner, outer)

    def shape_derivative(self, q):
        q = jnp.abs(q)
        inner = -3.0 * q + 2.25 * q**2
        outer = -0.75 * jnp.maximum(2.0 - q, 0.0) ** 2
        return jnp.where(q < 1.0, inner, outer)


class QuinticSpline(AbstractKernel):
    """M6 quintic spline, support 3h."""

    support: ClassVar[float] = 3.0
    default_hfact: ClassVar[float] = 1.0

    def shape(self, q):
        q = jnp.abs(q)
        t3 = jnp.maximum(3.0 - q, 0.0) ** 5
        t2 = jnp.maximum(2.0 - q, 0.0) ** 5
        t1 = jnp.maximum(1.0 - q, 0.0) ** 5
        return t3 - 6.0 * t2 + 15.0 * t1

    def shape_derivative(self, q):
        q = jnp.abs(q)
        t3 = jnp.maximum(3.0 - q, 0.0) ** 4
        t2 = jnp.maximum(2.0 - q, 0.0) ** 4
        t1 = jnp.maximum(1.0 - q, 0.0) ** 4
        return -5.0 * (t3 - 6.0 * t2 + 15.0 * t1)


class WendlandC4(AbstractKernel):
    """Wendland C4 (psi_{3,2}), written with support 2h as in Phantom."""

    support: ClassVar[float] = 2.0
    default_hfact: ClassVar[float] = 1.3

    def shape(self, q):
        s = 0.5 * jnp.abs(q)
        t = jnp.maximum(1.0 - s, 0.0)
        return t**6 * (1.0 + 6.0 * s + (35.0 / 3.0) * s**2)

    def shape_derivative(self, q):
        s = 0.5 * jnp.abs(q)
        t = jnp.maximum(1.0 - s, 0.0)
        # d/ds [t^6 (1 + 6 s + 35/3 s^2)] = -56/3 s (1 + 5 s) t^5; dq = 2 ds
        return 0.5 * (-(56.0 / 3.0) * s * (1.0 + 5.0 * s) * t**5)


# sigma_nu (1D, 2D, 3D) of the built-in kernels as `_normalisation`'s quadrature gives them in
# float64 at XLA's default optimisation level, to the bit (tests/test_kernels.py recomputes
# them): a process then compiles no kernel evaluation for them (~50 ms of a problem's first
# setup). A user's kernel, or a subclass of these, is integrated.
_NORMALISATIONS: dict[type, tuple[float, float, float]] = {
    CubicSpline: (0.6666666666666667, 0.45472840883398724, 0.3183098861837907),
    QuinticSpline: (0.008333333333333335, 0.0046614418478797826, 0.0026525823848649226),
    WendlandC4: (0.84375, 0.7161972439135305, 0.6154820064881895),
}

KERNELS: dict[str, type[AbstractKernel]] = {
    "cubic": CubicSpline,
    "quintic": QuinticSpline,
    "wendland-c4": WendlandC4,
}


def register_kernel(name: str):
    """Class decorator: make a kernel available by ``name`` (CLI ``--set kernel=name``)."""

    def deco(cls):
        if not issubclass(cls, AbstractKernel):
            raise TypeError(f"register_kernel: {cls} is not an AbstractKernel")
        KERNELS[name] = cls
        return cls

    return deco


def get_kernel(kernel: str | AbstractKernel) -> AbstractKernel:
    """A kernel instance from a name or an instance."""
    if isinstance(kernel, AbstractKernel):
        return kernel
    try:
        return KERNELS[kernel]()
    except KeyError:
        raise ValueError(
            f"kernel: unknown kernel {kernel!r}; allowed: {', '.join(sorted(KERNELS))}"
        ) from None
