"""Ahead-of-time compiled functions, cached for the session per (name, static arguments,
argument shapes), optionally with XLA compiler options (`compiled`)."""

from __future__ import annotations

import time

import equinox as eqx
import jax

__all__ = ["compiled"]

_CACHE: dict = {}


def _key(name, args, compiler_options):
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dynamic)
    static_leaves, static_def = jax.tree.flatten(static)
    options = tuple(sorted((compiler_options or {}).items()))
    return (name, options, treedef, static_def, tuple(static_leaves),
            tuple((a.shape, a.dtype, getattr(a, "weak_type", False),
                   getattr(a, "sharding", None)) for a in leaves))


def compiled(name: str, fn, args: tuple, compiler_options: dict | None = None):
    """``fn`` compiled for ``args`` (`equinox.filter_jit`: non-array leaves are static),
    from the session's cache or compiled now (and then cached; JAX's persistent cache, when
    on, may supply the executable).

    Args:
        name: a name for ``fn`` in the cache key (one per distinct function).
        fn: the function.
        args: a tuple of its arguments (a pytree).
        compiler_options: XLA compiler options for this compilation (e.g.
            ``{"xla_backend_optimization_level": 0}``), or None.

    Returns:
        (the compiled function, called as ``compiled(*args)``; seconds spent compiling now,
        0.0 from the session's cache).
    """
    key = _key(name, args, compiler_options)
    found = _CACHE.get(key)
    if found is not None:
        return found, 0.0
    start = time.perf_counter()
    out = eqx.filter_jit(fn).lower(*args).compile(compiler_options)
    _CACHE[key] = out
    return out, time.perf_counter() - start
