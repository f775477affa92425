"""Where a command's time goes: JAX's tracing, lowering and XLA compilation within host
phases (setup, run, plot).

JAX reports the duration of every top-level trace (``jaxpr_trace_duration``), lowering to
MLIR (``jaxpr_to_mlir_module_duration``), XLA compilation (``backend_compile_duration``) and
load from its persistent compilation cache (``cache_retrieval_time_sec``, timed inside the
compile event, so it is taken out of ``compile``) as `jax.monitoring` events. `phase_clock`
sums them over a block of host code and times the block, so that the rest, ``other``, is
what ran: compiled programs, host work and IO. The CLI prints one row per phase at the end
of ``jspmhd run`` (`format_table`), as Phantom prints its timers; a notebook can use it
the same way::

    with phase_clock() as setup:
        particles, config = jspmhd.problems.blast_wave()
    print(format_table({"setup": setup}))
"""

from __future__ import annotations

import contextlib
import time

import jax

__all__ = ["JAX_EVENTS", "COLUMNS", "phase_clock", "format_table", "parse_table"]

#: JAX's duration events and the column each is summed under
JAX_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache",
}
#: the columns of a phase's totals, in table order
COLUMNS = ("wall", "trace", "lower", "compile", "cache", "other")

_open: list[dict] = []  # the totals of the clocks running now (nested ones all count)


def _listener(event: str, duration: float, **_metadata) -> None:
    column = JAX_EVENTS.get(event)
    if column is not None:
        for totals in _open:
            totals[column] += duration


@contextlib.contextmanager
def phase_clock():
    """Time a block of host code and the JAX compilation work inside it.

    Yields a dict that, once the block has ended, holds (seconds) ``wall``, the block's
    wall time; ``trace``, ``lower``, ``compile``: JAX's top-level tracing, lowering to MLIR
    and XLA compilation in it; ``cache``: loads from the persistent compilation cache; and
    ``other``, the rest (running compiled programs, host work, IO; also loads from
    jspmhd's program store, `jspmhd._aot`). Clocks nest: an outer
    clock counts the events of the inner ones too. The listener is registered while any
    clock runs (`jax.monitoring`), so nothing is added to code outside a clock.
    """
    totals = dict.fromkeys(COLUMNS, 0.0)
    if not _open:
        jax.monitoring.register_event_duration_secs_listener(_listener)
    _open.append(totals)
    start = time.perf_counter()
    try:
        yield totals
    finally:
        totals["wall"] = time.perf_counter() - start
        del _open[next(i for i, t in enumerate(_open) if t is totals)]
        if not _open:
            jax.monitoring.unregister_event_duration_listener(_listener)
        # a load from the cache happens inside JAX's compile event: count it once, as a load
        totals["compile"] = max(totals["compile"] - totals["cache"], 0.0)
        jax_time = sum(totals[c] for c in set(JAX_EVENTS.values()))
        totals["other"] = max(totals["wall"] - jax_time, 0.0)


def format_table(phases: dict, total: float | None = None) -> str:
    """The phases' totals as a small table (seconds), one row per phase.

    Args:
        phases: name -> totals (`phase_clock`'s dict, or any dict with ``wall`` and some of
            the other columns).
        total: the whole command's wall time for a last line, or None.

    Returns: the table's text (no trailing newline).
    """
    head = f"{'time (s)':<10}" + "".join(f"{c:>9}" for c in COLUMNS)
    rows = [head]
    for name, totals in phases.items():
        rows.append(f"{name:<10}" + "".join(
            f"{totals[c]:9.2f}" if c in totals else f"{'-':>9}" for c in COLUMNS))
    if total is not None:
        rows.append(f"{'total':<10}{total:9.2f}")
    return "\n".join(rows)


def parse_table(text: str) -> dict:
    """`format_table`'s text back as ``{phase: {column: seconds}}`` (columns shown as ``-``
    left out; the ``total`` line as ``{"wall": seconds}``); lines before the header are
    skipped, so a command's whole output may be passed."""
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("time (s)")), None)
    if start is None:
        return {}
    out = {}
    for line in lines[start + 1:]:
        fields = line.split()
        if not fields or len(fields) > 1 + len(COLUMNS):
            break
        try:
            values = [None if f == "-" else float(f) for f in fields[1:]]
        except ValueError:
            break
        out[fields[0]] = {c: v for c, v in zip(COLUMNS, values) if v is not None}
    return out
