"""The tangents tied to a differentiated loop's initial carry (`jspmhd._tangents`): the
loop is linearized once, and the derivatives are those of the loop without the tie."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jspmhd
from jspmhd import _tangents, simulation


def _toy(c, x0, tie):
    """A two-carry scan whose second carry gains a tangent only after the first step."""
    init = (jnp.asarray(x0, float), jnp.zeros(()), jnp.int32(0))
    if tie:
        init = _tangents.tie_tangents(init, {"c": c, "label": "not an array"})

    def body(carry, _):
        a, b, n = carry
        return (a * c + 1.0, b + a * a, n + 1), a

    (a, b, n), ys = jax.lax.scan(body, init, None, length=4)
    return jnp.sum(ys) + a + b + n


def test_tie_keeps_values_and_derivatives_in_every_mode():
    for args in ((2.0, 1.0), (0.5, -3.0)):
        ref = _toy(*args, False)
        assert float(_toy(*args, True)) == float(ref)
        for argnums in (0, 1, (0, 1)):
            a = jax.grad(_toy, argnums)(*args, False)
            b = jax.grad(_toy, argnums)(*args, True)
            assert jax.tree.map(float, a) == jax.tree.map(float, b)
        (_, ta), (_, tb) = (jax.jvp(lambda c, t=t, x0=args[1]: _toy(c, x0, t), (args[0],),
                                    (1.0,)) for t in (False, True))
        assert float(ta) == float(tb)
    cs = jnp.array([0.5, 1.0, 2.0])
    np.testing.assert_array_equal(jax.vmap(jax.grad(_toy), (0, None, None))(cs, 1.0, True),
                                  jax.vmap(jax.grad(_toy), (0, None, None))(cs, 1.0, False))
    # nothing differentiated: the tree comes back as it went in, non-array leaves included
    tree = {"x": jnp.ones(3), "n": jnp.arange(2), "s": "static"}
    out = _tangents.tie_tangents(tree, jnp.asarray(2.0))
    assert out["s"] == "static" and out["n"].dtype == tree["n"].dtype
    for key in ("x", "n"):
        np.testing.assert_array_equal(out[key], tree[key])


def _scan_passes(fn, *args) -> list[int]:
    """The passes of each scan's fixed point while `jax.grad(fn)` is traced: the calls of
    JAX's internal `linearize_jaxpr` on a loop body, by the body's number of inputs
    (skipped where this JAX version has no such function). ``fn`` must not have been
    traced before (a cached trace is not linearized again)."""
    from jax._src.interpreters import ad

    if not hasattr(ad, "linearize_jaxpr"):
        pytest.skip("this JAX version linearizes scans differently")
    calls = []
    linearize = ad.linearize_jaxpr

    def counting(jaxpr, nonzeros, *a, **k):
        calls.append(len(nonzeros))
        return linearize(jaxpr, nonzeros, *a, **k)

    ad.linearize_jaxpr = counting
    try:
        jax.make_jaxpr(jax.grad(fn))(*args)
    finally:
        ad.linearize_jaxpr = linearize
    return calls


def test_the_fixed_point_takes_one_pass():
    # the scan body has 4 inputs (c, a, b, n). Without the tie, a gains a tangent in the
    # first pass, b in the second, the third confirms; with it the first pass is the fixed
    # point
    assert _scan_passes(lambda c: _toy(c, 1.0, False), 2.0).count(4) == 3
    assert _scan_passes(lambda c: _toy(c, 1.0, True), 2.0).count(4) == 1


def test_a_run_is_linearized_in_fewer_passes(monkeypatch):
    """jax.grad of a 2-step simulate with respect to tensile_eps (a scan of scans around a
    conditional step) is traced with a third of the linearizations or fewer. (Gradients
    through runs with the tie are checked against finite differences in test_integrate and
    test_tune; the tie's derivatives equal the untied ones above.)"""
    particles, config = jspmhd.problems.orszag_tang(resolution=8, tensile_eps=0.5)
    config = jspmhd.ensure_neighbours(particles, config)

    def loss(block_size):  # (a block size of its own: a trace of its own, not a cached one)
        def f(eps):
            cfg = config.replace(tensile_eps=eps, checks="off", block_size=block_size)
            return jnp.sum(jspmhd.simulate(particles, cfg, 2e-3, n_steps=2).particles.v ** 2)
        return f

    tied = _scan_passes(loss(10**6), 0.5)
    monkeypatch.setattr(simulation, "tie_evolved", lambda tree, anchor: tree)
    untied = _scan_passes(loss(10**6 + 1), 0.5)
    assert 3 * len(tied) <= len(untied), (tied, untied)
