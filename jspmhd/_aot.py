"""Ahead-of-time compiled functions, cached for the session per (name, static arguments,
argument shapes), optionally with XLA compiler options (`compiled`).

A program traced here is also kept on disk, as an exported StableHLO module
(`jax.export`), beside JAX's persistent compilation cache (``<cache dir>/jspmhd-programs``).
A later process (a rerun, the next notebook session) then loads it instead of tracing the
Python again, and JAX's cache supplies its executable: a rerun of the MHD blast wave spends
~0.1 s instead of ~3 s there (three chunk programs). The loaded program is the same
module, so the results are bitwise those of a traced one.

A stored program is used only where its key proves it is the same program:
- the key holds a hash of every source file of the jspmhd package, the versions of Python,
  jax, jaxlib, equinox and numpy, JAX's configuration, the backend and device kind, the
  compiler options, the argument shapes and dtypes, and the pickled static part of the
  arguments (every setting, by value);
- it is used only where every class and function in the static part (and the function
  itself) is defined in jspmhd or in the libraries above. A user's own kernel, switch or
  problem class, or a closure, is traced every time as before (its code is not in the key);
- arrays on several devices, multi-process runs and functions that cannot be exported
  (host callbacks) are traced every time too.

``JSPMHD_PROGRAM_CACHE=0`` (or ``JSPMHD_COMPILATION_CACHE=0``, or no JAX cache directory)
turns the store off. A function patched at run time (a test's monkeypatch) is not seen by
the key: turn the store off there.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import os
import pathlib
import pickle
import sys
import time
import types

import equinox as eqx
import jax

__all__ = ["compiled", "output_shapes"]

_CACHE: dict = {}
# programs traced / loaded from the store in this process (for tests and benchmarks)
counts = {"traced": 0, "loaded": 0, "stored": 0}
# output shapes (`output_shapes`) traced / loaded from the store in this process
shape_counts = {"traced": 0, "loaded": 0}

_OFF = ("0", "off", "no", "false")
# where the classes and functions of a stored program's static arguments may come from
_TRUSTED = frozenset({"jspmhd", "equinox", "jax", "jaxlib", "numpy", "ml_dtypes", "builtins",
                      "collections", "copyreg", "enum", "functools", "dataclasses", "types",
                      "typing", "diffrax", "lineax", "optimistix"})


class _ArrayLeaf(tuple):
    """An array leaf's place in a session cache key: (shape, dtype, weak type, sharding)
    (a type of its own, so that it never equals a static leaf's value)."""


def _key(name, args, compiler_options):
    # one flatten of the whole arguments (not a partition into two trees and two flattens):
    # this runs before every chunk of a run, ~1 ms less each
    leaves, treedef = jax.tree.flatten(args)
    options = tuple(sorted((compiler_options or {}).items()))
    return (name, options, treedef, tuple(
        _ArrayLeaf((a.shape, a.dtype, getattr(a, "weak_type", False),
                    getattr(a, "sharding", None))) if eqx.is_array(a) else a
        for a in leaves))


def compiled(name: str, fn, args: tuple, compiler_options: dict | None = None):
    """``fn`` compiled for ``args`` (`equinox.filter_jit`: non-array leaves are static),
    from the session's cache, else from the program store (see the module docstring), else
    traced and compiled now (and then cached and stored; JAX's persistent cache, when on,
    may supply the executable).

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
    out = _stored_or_exported(name, fn, args, compiler_options)
    if out is None:
        out = eqx.filter_jit(fn).lower(*args).compile(compiler_options)
        counts["traced"] += 1
    _CACHE[key] = out
    return out, time.perf_counter() - start


def output_shapes(name: str, fn, args: tuple):
    """``equinox.filter_eval_shape(fn, *args)`` (non-array leaves static, as in `compiled`;
    a pytree of `jax.ShapeDtypeStruct`), from the session's cache, else from the program
    store (keyed like `compiled`'s programs), else traced now (and then cached and stored).
    A run needs its loop state's shapes before it loads its programs: tracing a whole
    right-hand side for them took ~1.4 s of every run of the blast wave, reruns included.

    Args: name, fn, args as in `compiled`.

    Returns: the output's shapes, as `equinox.filter_eval_shape` gives them.
    """
    if any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(args)):
        return eqx.filter_eval_shape(fn, *args)  # inside a trace: nothing to key on
    key = ("shapes",) + _key(name, args, None)
    found = _CACHE.get(key)
    if found is not None:
        return found
    path = _store_path(name + "-shapes", fn, args, None)
    out = None
    if path is not None:
        try:
            out = pickle.loads(path.read_bytes())["shapes"]
            shape_counts["loaded"] += 1
        except Exception:  # absent or unreadable: trace anew
            out = None
    if out is None:
        out = eqx.filter_eval_shape(fn, *args)
        shape_counts["traced"] += 1
        if path is not None:
            blob = _pickled({"shapes": out})
            if blob is not None:
                _write_atomic(path, blob)
    _CACHE[key] = out
    return out


# ---------------------------------------------------------------------------------------
# the program store


def _store_dir() -> pathlib.Path | None:
    if (os.environ.get("JSPMHD_PROGRAM_CACHE", "1").lower() in _OFF
            or os.environ.get("JSPMHD_COMPILATION_CACHE", "1").lower() in _OFF):
        return None
    cache_dir = jax.config.jax_compilation_cache_dir
    if not cache_dir or jax.process_count() > 1:
        return None
    return pathlib.Path(cache_dir) / "jspmhd-programs"


@functools.cache
def _fingerprint() -> bytes:
    """What every stored program depends on besides its arguments: the package's sources,
    the library versions, JAX's configuration and the device."""
    import jaxlib
    import numpy

    h = hashlib.sha256()
    package = pathlib.Path(__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        h.update(str(path.relative_to(package)).encode())
        h.update(path.read_bytes())
    device = jax.devices()[0]
    h.update(repr((sys.version, jax.__version__, jaxlib.__version__, eqx.__version__,
                   numpy.__version__, device.platform, device.device_kind,
                   sorted((k, repr(v)) for k, v in jax.config.values.items()))).encode())
    return h.digest()


class _Untrusted(Exception):
    pass


class _CheckingPickler(pickle.Pickler):
    """Pickles by value, refusing classes and functions from outside `_TRUSTED` (their code
    is not in the key) and closures."""

    def reducer_override(self, obj):
        if isinstance(obj, (type, types.FunctionType, types.BuiltinFunctionType)):
            module = getattr(obj, "__module__", None) or ""
            if module.split(".")[0] not in _TRUSTED:
                raise _Untrusted(f"{module}.{getattr(obj, '__qualname__', obj)}")
            if getattr(obj, "__closure__", None):
                raise _Untrusted(f"closure {obj.__qualname__}")
        return NotImplemented


def _pickled(obj) -> bytes | None:
    """``obj`` pickled by `_CheckingPickler` without the memo, so that the bytes depend on
    the values only, not on which of them are shared objects; None where that fails."""
    buffer = io.BytesIO()
    pickler = _CheckingPickler(buffer, protocol=4)
    pickler.fast = True
    try:
        pickler.dump(obj)
    except Exception:  # untrusted, or not picklable: no stored program
        return None
    return buffer.getvalue()


class _Slot:
    """An output leaf's place in the stored output template: output array number ``index``."""

    def __init__(self, index: int):
        self.index = index


def _store_path(name, fn, args, compiler_options) -> pathlib.Path | None:
    """The store's file for ``fn`` on ``args`` (see the module docstring), or None where the
    store is off or does not apply."""
    store = _store_dir()
    if store is None:
        return None
    try:
        import flatbuffers  # noqa: F401  (jax.export's serialisation needs it)
    except ImportError:
        return None
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, in_tree = jax.tree.flatten(dynamic)
    if not all(isinstance(getattr(a, "sharding", None), (type(None),
                                                          jax.sharding.SingleDeviceSharding))
               for a in leaves):
        return None
    static_bytes = _pickled((fn, static))
    if static_bytes is None:
        return None
    h = hashlib.sha256(_fingerprint())
    h.update(static_bytes)
    h.update(repr((name, str(in_tree), sorted((compiler_options or {}).items()),
                   [(a.shape, str(a.dtype), bool(getattr(a, "weak_type", False)))
                    for a in leaves])).encode())
    return store / f"{name}-{h.hexdigest()[:40]}.pkl"


def _stored_or_exported(name, fn, args, compiler_options):
    """The compiled program from the store, or traced, exported and stored now; None where
    the store is off or does not apply (then the caller traces as before)."""
    path = _store_path(name, fn, args, compiler_options)
    if path is None:
        return None
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, in_tree = jax.tree.flatten(dynamic)

    loaded = _load(path)
    program = None
    if loaded is not None:
        exported, template = loaded
        try:
            program = _compile_exported(name, exported, leaves, compiler_options)
            counts["loaded"] += 1
        except Exception:  # a stored program that does not fit (a damaged file): trace anew
            program = None
    if program is None:
        exported, template, data = _export(fn, static, in_tree, leaves)
        if exported is None:
            return None
        counts["traced"] += 1
        if _save(path, data, template):
            counts["stored"] += 1
        program = _compile_exported(name, exported, leaves, compiler_options)
    slots, out_tree = jax.tree.flatten(template, is_leaf=lambda x: isinstance(x, _Slot))

    def run(*call_args):
        # (the array leaves in flatten order, as `eqx.filter` + `jax.tree.leaves` gives them,
        # without building the filtered tree: ~1 ms less per chunk of a run)
        outputs = program(*[a for a in jax.tree.leaves(call_args) if eqx.is_array(a)])
        return jax.tree.unflatten(out_tree, [outputs[s.index] if isinstance(s, _Slot) else s
                                             for s in slots])

    return run


def _compile_exported(name, exported, leaves, compiler_options):
    """The executable of the exported program for these flat arguments (from JAX's cache
    where it holds it)."""

    def call_exported(*flat):
        return exported.call(*flat)

    call_exported.__name__ = call_exported.__qualname__ = "jspmhd_" + name.replace("-", "_")
    with _without_lapack_setup(exported):
        return jax.jit(call_exported).lower(*leaves).compile(compiler_options)


@contextlib.contextmanager
def _without_lapack_setup(exported):
    """Lowering without JAX's set-up of its LAPACK kernels where ``exported`` calls none.

    Before it lowers any exported program for the CPU, JAX initializes its LAPACK kernels
    (``jax._src.export._export._ensure_backends_initialized``), and that imports SciPy's
    LAPACK bindings: 0.5 s of every process that loads a stored program (a Brio-Wu rerun
    took 5.0 s). The SPMHD programs call no LAPACK kernel, so the set-up is skipped where
    the module names none (a program that does still gets it). Where JAX has no such
    function, nothing changes. (The hook is replaced for the duration of this lowering
    only; lowerings run in the caller's thread.)"""
    try:
        from jax._src.export import _export as jax_export
    except ImportError:  # another JAX layout: lower as JAX does
        jax_export = None
    original = getattr(jax_export, "_ensure_backends_initialized", None)
    # (JAX's CPU LAPACK kernels are custom calls named lapack_*; a false match, e.g. a
    # source path in the debug locations, only keeps JAX's set-up)
    module = getattr(exported, "mlir_module_serialized", b"lapack_")
    if original is None or b"lapack_" in bytes(module):
        yield
        return
    jax_export._ensure_backends_initialized = lambda platforms: None
    try:
        yield
    finally:
        jax_export._ensure_backends_initialized = original


def _export(fn, static, in_tree, leaves):
    """(the exported program of ``fn`` on flat array arguments, as a serialised and
    reloaded `jax.export.Exported`: what a later process loads; the output template; the
    serialised bytes), or Nones where ``fn`` cannot be exported."""
    from jax import export

    holder = {}

    def flat(*flat_leaves):
        out = fn(*eqx.combine(jax.tree.unflatten(in_tree, flat_leaves), static))
        out_leaves, out_tree = jax.tree.flatten(out)
        arrays, slots = [], []
        for leaf in out_leaves:
            if eqx.is_array(leaf):
                slots.append(_Slot(len(arrays)))
                arrays.append(leaf)
            else:
                slots.append(leaf)
        holder["template"] = jax.tree.unflatten(out_tree, slots)
        return arrays

    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=getattr(a, "weak_type", False))
             for a in leaves]
    try:
        data = export.export(jax.jit(flat))(*specs).serialize()
    except Exception:  # e.g. a host callback: trace it the usual way
        return None, None, None
    data = bytes(data)
    return export.deserialize(data), holder["template"], data


def _load(path: pathlib.Path):
    """(Exported, template) from ``path``, or None (absent, unreadable or stale)."""
    from jax import export

    try:
        blob = pickle.loads(path.read_bytes())
        return export.deserialize(blob["exported"]), blob["template"]
    except Exception:  # absent, or written by something else: trace anew
        return None


def _save(path: pathlib.Path, data: bytes, template) -> bool:
    blob = _pickled({"exported": data, "template": template})
    if blob is None:
        return False
    return _write_atomic(path, blob)


def _write_atomic(path: pathlib.Path, blob: bytes) -> bool:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".{os.getpid()}.part")
        partial.write_bytes(blob)
        os.replace(partial, path)  # atomic: a concurrent reader sees all of it or nothing
    except OSError:  # a read-only cache: run without storing
        return False
    return True
