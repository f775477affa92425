"""The pair passes in blocks of rows: the block layout, and that blocking changes nothing but
round-off."""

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
    rows (taken as 65: 16 blocks and a padded last one) and of 100 rows."""
    particles, config = jspmhd.problems.orszag_tang(resolution=32)
    one = jspmhd.derivatives(particles, config.replace(block_size=10**6))
    for block_size in (64, 100):
        blocked = jspmhd.derivatives(particles, config.replace(block_size=block_size))
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(blocked)):
            a, b = np.asarray(a), np.asarray(b)
            if a.dtype.kind == "f":
                scale = max(float(np.max(np.abs(a))), 1e-300)
                assert float(np.max(np.abs(a - b))) <= 1e-12 * scale
            else:
                np.testing.assert_array_equal(a, b)
