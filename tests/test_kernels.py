"""Kernel normalisation, second moments and derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jspmhd import kernels

ALL = [kernels.CubicSpline(), kernels.QuinticSpline(), kernels.WendlandC4()]

# closed-form normalisations sigma_nu (1D, 2D, 3D)
SIGMA = {
    "CubicSpline": (2 / 3, 10 / (7 * np.pi), 1 / np.pi),
    "QuinticSpline": (1 / 120, 7 / (478 * np.pi), 1 / (120 * np.pi)),
    "WendlandC4": (27 / 32, 9 / (4 * np.pi), 495 / (256 * np.pi)),
}
# closed-form <x_i^2> / h^2 of the cubic spline (per axis)
CUBIC_SECOND_MOMENT = (1 / 3, 31 / 98, 3 / 10)


def _radial_integral(f, support, ndim, h):
    """Integral of f(r) over nu-dimensional space by Gauss-Legendre on unit pieces of q."""
    nodes, weights = np.polynomial.legendre.leggauss(50)
    total = 0.0
    for k in range(int(np.ceil(support))):
        a, b = k * h, min(k + 1.0, support) * h
        r = 0.5 * (b - a) * nodes + 0.5 * (a + b)
        surface = {1: 2.0, 2: 2 * np.pi * r, 3: 4 * np.pi * r**2}[ndim]
        total += 0.5 * (b - a) * np.sum(weights * surface * np.asarray(f(jnp.asarray(r))))
    return total


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: type(k).__name__)
@pytest.mark.parametrize("ndim", [1, 2, 3])
def test_normalisation(kernel, ndim):
    h = 0.37
    np.testing.assert_allclose(kernel.normalisation(ndim), SIGMA[type(kernel).__name__][ndim - 1],
                               rtol=1e-12)
    total = _radial_integral(lambda r: kernel.value(r, h, ndim), kernel.support, ndim, h)
    assert abs(total - 1.0) < 1e-10


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: type(k).__name__)
@pytest.mark.parametrize("ndim", [1, 2, 3])
def test_stored_normalisation_is_the_quadrature_to_the_bit(kernel, ndim):
    """The built-in kernels' sigma_nu are stored (no compiled evaluation in every process);
    they must be what the quadrature of `kernel.shape` gives (its last bit moves with XLA's
    optimisation level: the tests compile at level 0, the values are level 3's), and a
    subclass (another shape) must be integrated, not given its parent's value."""
    computed = kernels._normalisation.__wrapped__(type(kernel), ndim)
    assert kernel.normalisation(ndim) == pytest.approx(computed, rel=4e-16)

    class Doubled(type(kernel)):
        def shape(self, q):
            return 2.0 * super().shape(q)

    assert Doubled().normalisation(ndim) == pytest.approx(computed / 2.0, rel=1e-14)


@pytest.mark.parametrize("ndim", [1, 2, 3])
def test_cubic_second_moment(ndim):
    kernel, h = kernels.CubicSpline(), 0.37
    r2 = _radial_integral(lambda r: r**2 * kernel.value(r, h, ndim), 2.0, ndim, h)
    assert abs(r2 / ndim / h**2 - CUBIC_SECOND_MOMENT[ndim - 1]) < 1e-10


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: type(k).__name__)
@pytest.mark.parametrize("ndim", [1, 2, 3])
def test_moments_cartesian(kernel, ndim):
    """First moments vanish and second moments are isotropic (Cartesian lattice sum)."""
    h = 1.0
    n = {1: 4001, 2: 401, 3: 81}[ndim]
    ax = np.linspace(-kernel.support, kernel.support, n)
    dv = (ax[1] - ax[0]) ** ndim
    grid = np.stack(np.meshgrid(*([ax] * ndim), indexing="ij"), -1).reshape(-1, ndim)
    w = np.asarray(kernel.value(jnp.linalg.norm(grid, axis=-1), h, ndim))
    assert abs(np.sum(w) * dv - 1.0) < 2e-3 * ndim
    first = np.sum(w[:, None] * grid, axis=0) * dv
    assert np.max(np.abs(first)) < 1e-12
    second = np.einsum("n,ni,nj->ij", w, grid, grid) * dv
    off = second - np.diag(np.diag(second))
    assert np.max(np.abs(off)) < 1e-12
    np.testing.assert_allclose(np.diag(second), second[0, 0], rtol=1e-10)


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: type(k).__name__)
@pytest.mark.parametrize("ndim", [1, 2, 3])
def test_derivatives_match_finite_differences(kernel, ndim):
    h = 0.8
    r = jnp.linspace(0.01, kernel.support * h * 0.999, 97)
    eps = 1e-6
    fd_r = (kernel.value(r + eps, h, ndim) - kernel.value(r - eps, h, ndim)) / (2 * eps)
    np.testing.assert_allclose(kernel.gradient(r, h, ndim), fd_r, atol=1e-8)
    fd_h = (kernel.value(r, h + eps, ndim) - kernel.value(r, h - eps, ndim)) / (2 * eps)
    np.testing.assert_allclose(kernel.dh(r, h, ndim), fd_h, atol=1e-8)
    # and against autodiff of the value
    ad = jax.vmap(jax.grad(lambda rr: kernel.value(rr, h, ndim)))(r)
    np.testing.assert_allclose(kernel.gradient(r, h, ndim), ad, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("kernel", ALL, ids=lambda k: type(k).__name__)
def test_compact_support_and_sign(kernel):
    q = jnp.linspace(0, 4, 401)
    w, dw = kernel.shape(q), kernel.shape_derivative(q)
    assert np.all(np.asarray(w) >= 0) and np.all(np.asarray(dw) <= 1e-15)
    outside = np.asarray(q) >= kernel.support
    assert np.all(np.asarray(w)[outside] == 0) and np.all(np.asarray(dw)[outside] == 0)


def test_registry_and_errors():
    assert isinstance(kernels.get_kernel("quintic"), kernels.QuinticSpline)
    with pytest.raises(ValueError, match="kernel: unknown kernel 'gauss'; allowed"):
        kernels.get_kernel("gauss")

    @kernels.register_kernel("test-cubic")
    class MyCubic(kernels.CubicSpline):
        pass

    assert isinstance(kernels.get_kernel("test-cubic"), MyCubic)
    del kernels.KERNELS["test-cubic"]
