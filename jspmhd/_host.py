"""Host values as device arrays, without compiling anything.

Eager ``jax.numpy`` compiles a small XLA program for each operation, shape and dtype (10-60 ms
each in a fresh process, a cache load in the next one): ``jnp.asarray(numpy_array)`` compiles
a copy, ``jnp.zeros`` a broadcast, ``jnp.asarray(1.0, float)`` a conversion. Host code
(problem setups, the run driver, parameters given as Python floats) builds its values in
numpy and moves them with `jax.device_put`, which compiles nothing: a problem's setup
compiled a dozen such programs besides its density pass (~0.3 s of a first run).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["to_device", "zeros", "is_traced", "as_float"]


def is_traced(*values) -> bool:
    """Whether any leaf of ``values`` is a tracer (inside `jit`, `grad`, `vmap`, ...)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(values))


def to_device(value, dtype=None) -> jax.Array:
    """``jnp.asarray(value, dtype)`` without a compiled conversion: a tracer goes through
    ``jnp.asarray``; a device array of the right dtype is returned as it is; anything else
    (Python scalars, numpy arrays, device arrays of another dtype) is converted in numpy and
    transferred. ``dtype`` follows JAX's canonicalisation (float64 becomes float32 where
    x64 is off). The result is never weakly typed."""
    if isinstance(value, jax.core.Tracer):
        return jnp.asarray(value, dtype)
    target = None if dtype is None else jax.dtypes.canonicalize_dtype(dtype)
    if isinstance(value, jax.Array) and (target is None or value.dtype == target):
        return value
    array = np.asarray(value, dtype=target)
    return jax.device_put(array.astype(jax.dtypes.canonicalize_dtype(array.dtype), copy=False))


def zeros(shape, dtype) -> jax.Array:
    """``jnp.zeros(shape, dtype)`` made on the host (host code only: inside a trace it would
    be a constant of the program, where ``jnp.zeros`` is one broadcast)."""
    return to_device(np.zeros(shape, dtype=jax.dtypes.canonicalize_dtype(dtype)))


def as_float(value) -> jax.Array:
    """A float array for a parameter (a Python number, numpy or device array, or a tracer);
    keeps the precision of a floating-point array (float32 runs), else the default float."""
    if hasattr(value, "dtype") and jnp.issubdtype(value.dtype, jnp.floating):
        return to_device(value)
    return to_device(value, float)
