"""The time table of `jspmhd._timing`: JAX's compile work is attributed to the phase it
happens in, the columns add up to the wall time, and nothing is counted outside a clock."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax._src import monitoring as _monitoring

from jspmhd import _timing
from jspmhd._timing import COLUMNS, format_table, parse_table, phase_clock


def _fresh_function(seed: float):
    """A jitted function that no cache has seen (its constant differs per call)."""
    return jax.jit(lambda x: jnp.sin(x * seed) + jnp.cumsum(x) ** 2)


def test_a_compile_inside_a_clock_is_counted_in_it_and_its_parent():
    with phase_clock() as outer:
        with phase_clock() as inner:
            jax.block_until_ready(_fresh_function(float(np.random.default_rng().random()))(
                jnp.arange(7.0)))
        with phase_clock() as idle:
            sum(range(1000))
    assert inner["trace"] > 0 and inner["lower"] > 0
    assert inner["compile"] + inner["cache"] > 0
    assert idle["trace"] == idle["lower"] == idle["compile"] == idle["cache"] == 0
    for c in ("trace", "lower", "compile", "cache"):
        assert outer[c] >= inner[c]
    for t in (outer, inner, idle):  # other is the rest of the wall time
        jax_time = t["trace"] + t["lower"] + t["compile"] + t["cache"]
        assert t["other"] == max(t["wall"] - jax_time, 0.0) and t["wall"] > 0
    # every clock has ended: the listener is gone
    assert _timing._open == []
    assert _timing._listener not in _monitoring.get_event_duration_listeners()


def test_table_round_trips():
    phases = {"import": {"wall": 1.234},
              "run": dict(wall=10.0, trace=1.5, lower=0.75, compile=6.0, cache=0.25,
                          other=1.5)}
    text = format_table(phases, total=11.5)
    assert text.splitlines()[0].split() == ["time", "(s)", *COLUMNS]
    table = parse_table("some progress line\n" + text + "\nwrote x.h5")
    assert table["import"] == {"wall": 1.23}
    assert table["run"] == phases["run"]
    assert table["total"] == {"wall": 11.5}
    assert parse_table("no table here") == {}
