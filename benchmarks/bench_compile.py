"""Where a first run's compile time goes: the chunk program `jspmhd run` compiles, in-process.

    python benchmarks/bench_compile.py [blast-wave] [--repeat 3] [--levels 1,3] [--stages]
                                       [--set key=value ...]

Sets the problem up at its defaults and captures the arguments of the first chunk program
the run would compile (`jspmhd.simulation._chunk_fn`). It traces + lowers that program once
and compiles it ``--repeat`` times afresh (JAX's persistent cache is off), and prints the
times and the program's size after XLA's optimisations (fusions, reduce-windows: the prefix
sums of the neighbour build, instructions).

``--levels 1,3`` compiles at each of XLA's backend optimisation levels in turn (3 is XLA's
default) and times the chunk from the initial state to the first output (the steps'
speed at that level), and says whether the levels give bitwise the same state.
``--stages`` also compiles the stages of one evaluation alone: the neighbour build, the
build with the density solve and the equation of state, with the gradient pass, and the
whole right-hand side (each stage's share is the difference to the one before).

Compile times drift with the machine by tens of percent within minutes: compare variants
by the minima of repeats taken side by side, as here.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import sys
import time

os.environ["JSPMHD_COMPILATION_CACHE"] = "0"
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))  # (bench_rhs's stages)

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

import jspmhd  # noqa: E402
from jspmhd import _aot, problems  # noqa: E402


class _Captured(Exception):
    pass


def chunk_arguments(problem: str, changes: dict):
    """(function, arguments) of the first chunk program `jspmhd.run` would compile for the
    registered ``problem`` set up with ``changes``."""
    found = {}
    original = _aot.compiled

    def capture(name, fn, args, compiler_options=None):
        if name == "chunk":
            found["chunk"] = (fn, args)
            raise _Captured
        return original(name, fn, args, compiler_options)

    spec = problems.get_problem(problem)
    particles, config = spec.setup(**changes)
    _aot.compiled = capture
    try:
        jspmhd.run(particles, config, spec.t_end, output_every=spec.t_end / 10,
                   progress=False, log=None)
    except _Captured:
        pass
    finally:
        _aot.compiled = original
    return found["chunk"]


def _best_compile(lowered, repeat: int, options: dict | None = None):
    """(the fastest of ``repeat`` fresh compilations in seconds, all times, the last one)."""
    times = []
    for i in range(repeat):
        # (an option of its own each time: JAX keeps a compiled program per options)
        opts = dict(options or {}, xla_dump_max_hlo_modules=-1 - i)
        start = time.perf_counter()
        compiled = lowered.compile(opts)
        times.append(time.perf_counter() - start)
    return min(times), times, compiled


def stage_compile_times(particles, config, repeat: int) -> dict:
    """Fastest compile (s) of the stages of one evaluation (`bench_rhs.stages`), each
    program alone."""
    from bench_rhs import stages

    labels = {"build": "build", "solved": "build+density+eos",
              "to_gradients": "+gradient pass", "rhs": "+force pass (RHS)"}
    return {labels[name]: round(_best_compile(eqx.filter_jit(fn).lower(*args), repeat)[0], 3)
            for name, (fn, args) in stages(particles, config).items()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem", nargs="?", default="blast-wave")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--levels", default=None,
                    help="comma-separated XLA backend optimisation levels, e.g. 1,3")
    ap.add_argument("--stages", action="store_true",
                    help="also compile the stages of one evaluation alone")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    from jspmhd.cli import _parse_sets

    fn, fargs = chunk_arguments(args.problem, _parse_sets(args.set))
    start = time.perf_counter()
    lowered = eqx.filter_jit(fn).lower(*fargs)
    out = {"problem": args.problem, "trace_lower_s": round(time.perf_counter() - start, 3)}
    levels = [None] if args.levels is None else [int(v) for v in args.levels.split(",")]
    # the chunk from the initial state (its first slot the initial evaluation) to the first
    # output time
    t_first = problems.get_problem(args.problem).t_end / 10
    steps_args = fargs[:3] + (np.asarray(t_first, fargs[3].dtype),) + fargs[4:]
    finals = {}
    for level in levels:
        options = None if level is None else {"xla_backend_optimization_level": level}
        best, times, compiled = _best_compile(lowered, args.repeat, options)
        key = "default" if level is None else f"level {level}"
        out[f"compile_s ({key})"] = [round(t, 3) for t in times]
        if level is not None:
            jax.block_until_ready(compiled(*steps_args))  # warm up
            runs = []
            for _ in range(3):
                start = time.perf_counter()
                finals[level] = jax.block_until_ready(compiled(*steps_args))
                runs.append(time.perf_counter() - start)
            out[f"chunk_s ({key})"] = round(min(runs), 4)
            out["chunk_steps"] = int(finals[level][0].step)
    if len(finals) > 1:
        leaves = [jax.tree.leaves(f) for f in finals.values()]
        out["levels_bitwise_equal"] = all(
            all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(leaves[0], other))
            for other in leaves[1:])
    text = compiled.compiled.as_text()
    out.update(fusions=len(re.findall(r" fusion\(", text)),
               reduce_windows=len(re.findall(r" reduce-window\(", text)),
               instructions=sum(1 for line in text.splitlines() if " = " in line))
    if args.stages:
        carry = fargs[2]
        config = fargs[1]
        out["stages_compile_s"] = stage_compile_times(carry.particles, config, args.repeat)
    for key, value in out.items():
        print(f"{key:28s} {value}")
    return out


if __name__ == "__main__":
    main()
