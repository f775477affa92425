"""The pair passes in blocks of rows: the block layout, and that blocking changes nothing but
round-off."""

import dataclasses

import jax
import numpy as np
import pytest

import jspmhd
from jspmhd import _pairs


@pytest.mark.parametrize("rows", [1, 63, 64, 1000, 16384, 17408, 110592])
@pytest.mark.parametrize("n_blocks", [1, 2, 3, 64, 68, 128, 1265])
def test_blocks_cover_the_rows_and_avoid_multiples_of_64(rows, n_blocks):
    blocks, size = _pairs._blocks_of(rows, n_blocks)
    assert size % 64 != 0
    assert blocks * size >= rows > (blocks - 1) * size  # every row, no empty block
    assert blocks <= n_blocks
    assert size <= -(-rows // n_blocks) + 1  # at most one row more than asked


def test_blocked_derivatives_equal_one_block_to_round_off():
    """Orszag-Tang 32^2 (1024 particles, tail rows) with one block against blocks of 64
    rows (taken as 65: 16 blocks and a padded last one) and of 100 rows. A field that is
    zero up to round-off (max ~1e-15) is compared on the scale 1e-3 of the state's values:
    compiled optimised, its round-off differs by 1.6e-16 between the layouts."""
    particles, config = jspmhd.problems.orszag_tang(resolution=32)
    one = jspmhd.derivatives(particles, config.replace(block_size=10**6))
    for block_size in (64, 100):
        blocked = jspmhd.derivatives(particles, config.replace(block_size=block_size))
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(blocked)):
            a, b = np.asarray(a), np.asarray(b)
            if a.dtype.kind == "f":
                scale = max(float(np.max(np.abs(a))), 1e-3)
                assert float(np.max(np.abs(a - b))) <= 1e-12 * scale
            else:
                np.testing.assert_array_equal(a, b)


def test_gradient_through_blocked_pair_passes_equals_one_block():
    """Reverse-mode through the blocked pair passes (a `lax.map` whose body is
    rematerialised in the backward pass): d(loss)/d(tensile_eps, x) of a 3-step run equal the
    single-block gradients to round-off (blocks of 100 rows: the `lax.map` path).

    Compiled at XLA's optimisation level 1: at the level 0 of the default test run the two
    position gradients differ by up to 3e-4 relative (with or without the remat; optimised
    they agree to 1e-15), another level-0 miscompilation like the one in test_blast_3d.
    Level 1 already agrees (9e-15 for eps, 2e-15 for x), as the default level 3 does, and
    compiles the two gradients in 23 instead of 30 s."""
    particles, config = jspmhd.problems.orszag_tang(resolution=16, tensile_eps=0.5)

    def loss(eps, x, block_size):
        cfg = config.replace(block_size=block_size, tensile_eps=eps, checks="off")
        p = jspmhd.simulate(dataclasses.replace(particles, x=x), cfg, 3e-3, n_steps=3)
        return jax.numpy.sum(p.particles.v ** 2) + jax.numpy.sum(p.particles.energy)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2,
                   compiler_options={"xla_backend_optimization_level": 1})
    grads = {b: grad(0.5, particles.x, b) for b in (10**6, 100)}
    for a, b in zip(jax.tree.leaves(grads[10**6]), jax.tree.leaves(grads[100])):
        a, b = np.asarray(a), np.asarray(b)
        scale = max(float(np.max(np.abs(a))), 1e-300)
        assert float(np.max(np.abs(a - b))) <= 1e-12 * scale
    assert float(np.max(np.abs(np.asarray(grads[100][1])))) > 0.0
