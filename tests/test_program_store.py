"""The program store of `jspmhd._aot`: a program traced in one process is loaded, not traced,
in the next one, gives bitwise the same results, and is never used where its key cannot
prove that it is the same program."""

from __future__ import annotations

import ast
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jspmhd import _aot, density
from jspmhd.kernels import CubicSpline, QuinticSpline

pytest.importorskip("flatbuffers")


class UsersKernel(CubicSpline):
    """A kernel class from outside jspmhd (its code is not in the store's key)."""


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A fresh store in ``tmp_path`` (the default test run turns the store off), and an
    empty session cache, so that every compile below goes through the store."""
    monkeypatch.setattr(_aot, "_store_dir", lambda: tmp_path)
    monkeypatch.setattr(_aot, "_CACHE", {})
    monkeypatch.setattr(_aot, "counts", {"traced": 0, "loaded": 0, "stored": 0})
    monkeypatch.setattr(_aot, "shape_counts", {"traced": 0, "loaded": 0})
    return tmp_path


def _density_args(kernel, n=64, seed=0):
    rng = np.random.default_rng(seed)
    r = jnp.asarray(rng.uniform(0.0, 2.0, (n, 8)))
    m_b = jnp.asarray(rng.uniform(0.5, 1.5, (n, 8)))
    m = jnp.asarray(rng.uniform(0.5, 1.5, n))
    h = jnp.asarray(rng.uniform(0.8, 1.2, n))
    return (kernel, 2, r, m, m_b, h)


def _compile(args):
    fn, _ = _aot.compiled("test-density-sum", density.density_sum, args)
    return fn(*args)


def test_a_stored_program_is_loaded_not_traced_and_gives_the_same_bits(store):
    args = _density_args(CubicSpline())
    first = _compile(args)
    assert _aot.counts == {"traced": 1, "loaded": 0, "stored": 1}
    assert len(list(store.glob("*.pkl"))) == 1
    reference = jax.jit(density.density_sum, static_argnums=(0, 1))(*args)
    assert np.array_equal(np.asarray(first), np.asarray(reference))

    _aot._CACHE.clear()  # as in a new process
    second = _compile(args)
    assert _aot.counts == {"traced": 1, "loaded": 1, "stored": 1}
    assert np.array_equal(np.asarray(second), np.asarray(first))

    # new values of the same shapes: the same program, no trace
    _aot._CACHE.clear()
    other = _density_args(CubicSpline(), seed=1)
    assert np.array_equal(np.asarray(_compile(other)),
                          np.asarray(jax.jit(density.density_sum, static_argnums=(0, 1))(*other)))
    assert _aot.counts["traced"] == 1 and _aot.counts["loaded"] == 2


def test_output_shapes_are_stored_and_loaded_like_programs(store):
    """`_aot.output_shapes` gives `equinox.filter_eval_shape`'s result; a new session loads
    it from the store without a trace, other shapes are traced anew, and a user's class is
    not stored."""
    args = _density_args(CubicSpline())
    expected = eqx.filter_eval_shape(density.density_sum, *args)
    assert _aot.output_shapes("test-shapes", density.density_sum, args) == expected
    assert _aot.shape_counts["traced"] == 1 and len(list(store.glob("*.pkl"))) == 1
    _aot._CACHE.clear()  # as in a new process
    assert _aot.output_shapes("test-shapes", density.density_sum, args) == expected
    assert _aot.shape_counts == {"traced": 1, "loaded": 1}
    longer = _density_args(CubicSpline(), n=96)
    assert (_aot.output_shapes("test-shapes", density.density_sum, longer)
            == eqx.filter_eval_shape(density.density_sum, *longer))
    assert _aot.shape_counts["traced"] == 2
    users = _density_args(UsersKernel())
    _aot.output_shapes("test-shapes", density.density_sum, users)
    assert len(list(store.glob("*.pkl"))) == 2


def test_a_different_static_setting_or_shape_is_a_different_program(store):
    _compile(_density_args(CubicSpline()))
    _compile(_density_args(QuinticSpline()))
    _compile(_density_args(CubicSpline(), n=32))
    assert _aot.counts["traced"] == 3 and _aot.counts["loaded"] == 0
    assert len(list(store.glob("*.pkl"))) == 3


def test_a_users_class_or_a_closure_is_never_stored(store):
    args = _density_args(UsersKernel())
    value = _compile(args)
    assert list(store.glob("*.pkl")) == []
    assert _aot.counts == {"traced": 1, "loaded": 0, "stored": 0}
    assert np.array_equal(np.asarray(value),
                          np.asarray(_compile(_density_args(CubicSpline()))))
    scale = 2.0
    assert _aot._pickled((lambda x: scale * x, None)) is None
    assert _aot._pickled((density.density_sum, CubicSpline())) is not None


def test_a_damaged_store_file_is_traced_again_and_rewritten(store):
    args = _density_args(CubicSpline())
    first = _compile(args)
    (path,) = store.glob("*.pkl")
    path.write_bytes(b"not a program")
    _aot._CACHE.clear()
    again = _compile(args)
    assert _aot.counts == {"traced": 2, "loaded": 0, "stored": 2}
    assert np.array_equal(np.asarray(again), np.asarray(first))
    _aot._CACHE.clear()
    _compile(args)
    assert _aot.counts["loaded"] == 1


def test_a_stored_program_that_does_not_fit_is_traced_again(store):
    """A file under a key whose program takes other shapes (as a damaged or foreign file
    could): the compile of the loaded program fails, and the function is traced instead."""
    small, large = _density_args(CubicSpline(), n=32), _density_args(CubicSpline(), n=64)
    _compile(large)
    (large_file,) = store.glob("*.pkl")
    _aot._CACHE.clear()
    _compile(small)
    small_file = next(f for f in store.glob("*.pkl") if f != large_file)
    small_file.write_bytes(large_file.read_bytes())
    _aot._CACHE.clear()
    counts = dict(_aot.counts)
    value = _compile(small)
    assert _aot.counts["traced"] == counts["traced"] + 1
    assert _aot.counts["loaded"] == counts["loaded"]
    assert np.array_equal(np.asarray(value), np.asarray(
        jax.jit(density.density_sum, static_argnums=(0, 1))(*small)))


def test_the_store_follows_the_cache_switches(monkeypatch):
    monkeypatch.setenv("JSPMHD_PROGRAM_CACHE", "1")
    monkeypatch.delenv("JSPMHD_COMPILATION_CACHE", raising=False)
    if not jax.config.jax_compilation_cache_dir:
        pytest.skip("no compilation cache directory in this process")
    assert str(_aot._store_dir()) == os.path.join(jax.config.jax_compilation_cache_dir,
                                                  "jspmhd-programs")
    monkeypatch.setenv("JSPMHD_COMPILATION_CACHE", "0")
    assert _aot._store_dir() is None
    monkeypatch.delenv("JSPMHD_COMPILATION_CACHE")
    monkeypatch.setenv("JSPMHD_PROGRAM_CACHE", "off")
    assert _aot._store_dir() is None


RUN = """
import sys, numpy as np
import jspmhd
from jspmhd import _aot
p, c = jspmhd.problems.brio_wu(resolution=80)
out, _ = jspmhd.run(p, c, 0.004, output_every=0.002, progress=False, log=None)
np.save(sys.argv[1], np.concatenate([np.asarray(out.x).ravel(), np.asarray(out.v).ravel(),
                                     np.asarray(out.Brho).ravel(), np.asarray(out.h)]))
print(dict(_aot.counts, **{"shapes_" + k: v for k, v in _aot.shape_counts.items()},
           lapack="scipy.linalg.cython_lapack" in sys.modules))
"""


def test_a_second_process_loads_every_program_of_a_run(tmp_path):
    """Two processes run the same short Brio-Wu run with one cache directory: the second
    traces nothing (setup and chunks) and ends in bitwise the same state. Neither loads
    SciPy's LAPACK bindings (0.5 s), which JAX's lowering of a stored program set up for
    programs that call LAPACK (`_aot._without_lapack_setup`)."""
    env = dict(os.environ, JSPMHD_CACHE_DIR=str(tmp_path / "cache"), JSPMHD_PROGRAM_CACHE="1")
    env.pop("JSPMHD_COMPILATION_CACHE", None)
    counts = []
    for k in range(2):
        proc = subprocess.run([sys.executable, "-c", RUN, str(tmp_path / f"state{k}.npy")],
                              capture_output=True, text=True, env=env, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        counts.append(ast.literal_eval(proc.stdout.strip().splitlines()[-1]))
    assert counts[0]["traced"] >= 2 and counts[0]["stored"] == counts[0]["traced"]
    assert counts[0]["shapes_traced"] >= 1 and counts[0]["shapes_loaded"] == 0
    assert counts[1] == {"traced": 0, "loaded": counts[0]["traced"], "stored": 0,
                         "shapes_traced": 0, "shapes_loaded": counts[0]["shapes_traced"],
                         "lapack": False}
    assert not counts[0]["lapack"]
    assert np.array_equal(np.load(tmp_path / "state0.npy"), np.load(tmp_path / "state1.npy"))


CHOLESKY = """
import sys, numpy as np
import jax, jax.numpy as jnp
import jspmhd
from jspmhd import _aot
a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]])
fn, _ = _aot.compiled("cholesky", jax.lax.linalg.cholesky, (jnp.asarray(a),))
factor = np.asarray(fn(jnp.asarray(a)))
np.testing.assert_allclose(factor @ factor.T, a, rtol=1e-14, atol=1e-15)
print(dict(_aot.counts))
"""


def test_a_stored_program_that_calls_lapack_runs_in_a_new_process(tmp_path):
    """A stored program with a LAPACK call (a Cholesky factorisation) still gets JAX's
    LAPACK set-up when a new process loads it: it runs, and its factor is right."""
    env = dict(os.environ, JSPMHD_CACHE_DIR=str(tmp_path / "cache"), JSPMHD_PROGRAM_CACHE="1")
    env.pop("JSPMHD_COMPILATION_CACHE", None)
    counts = []
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-c", CHOLESKY], capture_output=True,
                              text=True, env=env, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        counts.append(ast.literal_eval(proc.stdout.strip().splitlines()[-1]))
    assert counts == [{"traced": 1, "loaded": 0, "stored": 1},
                      {"traced": 0, "loaded": 1, "stored": 0}]
