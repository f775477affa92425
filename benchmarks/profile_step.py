"""Where one leapfrog step spends its time, kernel by kernel (XLA's own trace events).

    python benchmarks/profile_step.py [--resolution 128] [--state RUN.h5] [--snapshot -1]
                                      [--problem NAME] [--steps 10] [--top 30]
                                      [--dtype float64]

Compiles one step of `jspmhd.run`'s loop (the evaluation, the integrator and the
diagnostics row) for Orszag-Tang (or a snapshot of a run file, with its capacities, or a
registered problem's initial state with ``--problem``), runs
it ``--steps`` times under `jax.profiler.trace` with a Perfetto trace, and prints for the
``--top`` compiled kernels (XLA fusions and other HLO instructions) their time per step,
their calls per step (a kernel inside the pair passes' ``lax.map`` runs once per block of
rows) and their output shape, which says which sum it is (e.g. ``f64[53,329,3]``: a
3-vector pair sum over 53 blocks of 329 rows). The kernels' times can add up to more than
the step's wall time: XLA:CPU runs independent kernels on several threads.

Differences of separately compiled stages (`bench_rhs.py`) move with XLA's fusion
decisions; this profile times the kernels of the one program that runs.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import pathlib
import re
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from bench_rhs import _state  # noqa: E402  (the state and its label, as bench_rhs times it)

from jspmhd.integrate import Leapfrog  # noqa: E402
from jspmhd.simulation import _pending_carry, _take_step, _unchecked  # noqa: E402

_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%(\S+) = (\S+) ([\w-]+)\(", re.MULTILINE)


def _kernel_events(trace_dir: str, names) -> tuple[dict, dict]:
    """Summed durations (us) and call counts of the trace's events that are kernels."""
    files = glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True)
    if not files:
        raise RuntimeError("the profiler wrote no Perfetto trace")
    with gzip.open(files[0]) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("name") in names:
            total[e["name"]] += e.get("dur", 0)
            calls[e["name"]] += 1
    return total, calls


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--state", default=None, help="a run file (HDF5) to take the state from")
    ap.add_argument("--snapshot", type=int, default=-1)
    ap.add_argument("--problem", default=None,
                    help="a registered problem's initial state at its default size")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--block-size", type=int, default=None,
                    help="rows per block of the pair passes (Config.block_size)")
    args = ap.parse_args(argv)

    particles, config, label = _state(args)
    if args.block_size is not None:
        config = config.replace(block_size=args.block_size)
    config = _unchecked(config)  # as run's chunks are compiled
    integrator = Leapfrog()

    def one_step(carry):
        return _take_step(integrator, config, carry, carry.rates.dt, carry.t + carry.rates.dt)

    step = jax.jit(one_step)  # (the carry holds arrays only; the rest is closed over)
    # the first call does the pending state's initial evaluation, the second a step
    carry = step(_pending_carry(integrator, particles, config,
                                jnp.asarray(0.0, particles.x.dtype), 0))
    carry = jax.block_until_ready(step(carry))
    hlo = step.lower(carry).compile().as_text()
    shapes = {name: (shape, op) for name, shape, op in _INSTRUCTION.findall(hlo)}
    walls = []
    for _ in range(args.steps):  # the step's own time, without the profiler
        start = time.perf_counter()
        carry = jax.block_until_ready(step(carry))
        walls.append(time.perf_counter() - start)
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            for _ in range(args.steps):
                carry = jax.block_until_ready(step(carry))
        total, calls = _kernel_events(trace_dir, shapes)
    wall = sorted(walls)[len(walls) // 2]

    print(f"device   {jax.devices()[0].device_kind} ({jax.default_backend()})")
    print(f"state    {label}, {particles.n} particles, {particles.x.dtype}")
    print(f"step     {1e3 * wall:.2f} ms (median wall, without the profiler); kernels "
          f"{1e-3 * sum(total.values()) / args.steps:.2f} ms per step summed over threads")
    print(f"{'ms/step':>8} {'calls':>6}  {'kernel':44s} output")
    rows = []
    for name, us in total.most_common(args.top):
        shape, op = shapes[name]
        row = dict(name=name, op=op, shape=shape, ms_per_step=1e-3 * us / args.steps,
                   calls_per_step=calls[name] / args.steps)
        rows.append(row)
        print(f"{row['ms_per_step']:8.3f} {row['calls_per_step']:6.1f}  {name[:44]:44s} "
              f"{shape[:60]}")
    return rows


if __name__ == "__main__":
    main()
