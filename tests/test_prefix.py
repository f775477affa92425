"""Integer prefix sums and compaction (`jspmhd._prefix`): `jnp.cumsum`'s and `jnp.nonzero`'s
values to the bit, in programs without a reduce-window."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jspmhd import _prefix


@pytest.mark.parametrize("shape, axis", [
    ((1,), 0), ((7,), 0), ((32,), 0), ((33,), 0), ((1091,), 0), ((32 * 32 + 5,), 0),
    ((40000,), 0), ((5, 9), 1), ((9, 5), 0), ((3, 70, 4), 1), ((6, 0), 1), ((4, 11), -1)])
@pytest.mark.parametrize("dtype", [jnp.int32, jnp.int64])
def test_cumsum_equals_jnp_cumsum(shape, axis, dtype):
    rng = np.random.default_rng(sum(shape) + axis)
    x = jnp.asarray(rng.integers(-50, 1000, shape), dtype)
    out = jax.jit(lambda v: _prefix.cumsum(v, axis))(x)
    expected = jnp.cumsum(x, axis=axis, dtype=dtype)
    assert out.dtype == expected.dtype and out.shape == expected.shape
    np.testing.assert_array_equal(np.asarray(out), np.asarray(expected))


def test_cumsum_rejects_floats_and_scalars():
    with pytest.raises(TypeError, match="integer"):
        _prefix.cumsum(jnp.ones(4))
    with pytest.raises(ValueError, match="at least one axis"):
        _prefix.cumsum(jnp.int32(3))


@pytest.mark.parametrize("n, fraction, size", [
    (1, 1.0, 1), (10, 0.5, 3), (10, 0.5, 10), (1000, 0.02, 64), (10000, 0.05, 632),
    (10000, 0.0, 16), (10000, 1.0, 600), (0, 0.0, 4)])
def test_first_true_equals_jnp_nonzero(n, fraction, size):
    mask = jnp.asarray(np.random.default_rng(n + size).random(n) < fraction)
    out, count = jax.jit(lambda m: _prefix.first_true(m, size, n))(mask)
    expected = jnp.nonzero(mask, size=size, fill_value=n)[0].astype(jnp.int32)
    assert out.dtype == jnp.int32 and count.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(out), np.asarray(expected))
    assert int(count) == int(np.sum(np.asarray(mask)))


def test_first_true_rejects_a_2d_mask():
    with pytest.raises(ValueError, match="1D"):
        _prefix.first_true(jnp.ones((2, 2), bool), 2, 4)


def test_prefix_programs_hold_no_reduce_window():
    """The point of the module: XLA:CPU compiles a reduce-window (what `jnp.cumsum` lowers
    to, and `jnp.nonzero` uses) as an LLVM module of its own, several for a long axis."""
    x = jnp.arange(10000, dtype=jnp.int32) % 7

    def program_text(fn):
        return jax.jit(fn).lower(x).compile().as_text()

    def windows(text):
        return len(re.findall(r" reduce-window\(", text))

    assert windows(program_text(jnp.cumsum)) > 0  # (what it replaces does hold them)
    assert windows(program_text(_prefix.cumsum)) == 0
    assert windows(program_text(lambda v: _prefix.cumsum(v.reshape(1000, 10), axis=1))) == 0
    assert windows(program_text(lambda v: _prefix.first_true(v == 3, 500, 10000))) == 0
