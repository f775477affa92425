"""Host values as device arrays (`jspmhd._host`): the dtypes `jax.numpy` would give, and
nothing compiled on the way."""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jspmhd import _host
from jspmhd._state import Box


def _compiles(fn):
    """(fn's result, the number of XLA compilations while it ran)."""
    count = []

    class Count(logging.Handler):
        def emit(self, record):
            if record.getMessage().startswith("Finished XLA compilation"):
                count.append(1)

    handler = Count()
    logging.getLogger("jax").addHandler(handler)
    try:
        with jax.log_compiles(True):
            out = fn()
    finally:
        logging.getLogger("jax").removeHandler(handler)
    return out, len(count)


@pytest.mark.parametrize("value, dtype", [
    (1.5, float), (np.arange(7, dtype=np.float32), None), (np.arange(5), jnp.int32),
    (np.zeros((3, 2)), jnp.float32), (True, bool)])
def test_to_device_matches_jnp_asarray_and_compiles_nothing(value, dtype):
    expected = jnp.asarray(value, dtype)
    out, compiles = _compiles(lambda: _host.to_device(value, dtype))
    assert isinstance(out, jax.Array) and not out.weak_type
    assert out.dtype == expected.dtype and out.shape == expected.shape
    np.testing.assert_array_equal(np.asarray(out), np.asarray(expected))
    assert compiles == 0


def test_zeros_and_as_float_keep_dtypes_and_compile_nothing():
    (z, f64, f32), compiles = _compiles(lambda: (
        _host.zeros((4, 3), jnp.float32), _host.as_float(0.25),
        _host.as_float(np.float32(0.25))))
    assert compiles == 0
    assert z.dtype == jnp.float32 and z.shape == (4, 3) and not np.any(np.asarray(z))
    assert f64.dtype == jnp.asarray(0.25, float).dtype and float(f64) == 0.25
    assert f32.dtype == jnp.float32


def test_traced_values_stay_traced_and_differentiable():
    """Inside a trace the helpers are jax.numpy (a numpy array would be a constant of the
    program, with no derivative): gradients flow through a box built from a tracer."""
    def volume(length):
        return Box([0.0, 0.0], jnp.stack([length, 2.0 * length])).volume

    assert float(jax.grad(volume)(3.0)) == pytest.approx(12.0)
    assert float(jax.grad(lambda a: _host.as_float(a) ** 2)(3.0)) == pytest.approx(6.0)


def test_a_concrete_box_computes_on_the_host_like_the_traced_one():
    box = Box([-0.5, 0.1], [0.5, 0.75], periodic=(True, False))
    x = np.array([[0.75, 0.2], [-0.5, 0.9], [0.1, 0.1], [-1.75, 0.3]])
    wrapped, compiles = _compiles(lambda: (box.size, box.volume, box.wrap(x)))
    assert compiles == 0
    traced = jax.jit(lambda b, y: (b.size, b.volume, b.wrap(y)))(box, x)
    for host, device in zip(wrapped, traced):
        np.testing.assert_array_equal(np.asarray(host), np.asarray(device))
