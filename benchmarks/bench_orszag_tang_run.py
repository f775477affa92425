"""Benchmark of a full run: ``jspmhd run orszag-tang`` with its defaults, through the API.

Usage: python benchmarks/bench_orszag_tang_run.py [--resolution 128] [--t-end 0.5]
       [--dtype float64] [--no-output]

Sets up the Orszag-Tang vortex (128^2 particles), runs it to t = 0.5 with snapshots every
t_end/10 written to a temporary HDF5 file (as the CLI does; ``--no-output`` skips the file)
and prints the setup time, the wall time of the run including compilation, the compile time,
the number of steps and the particle-steps per second (excluding compilation). For
comparison: ndspmhd takes 26 s and 480 steps for this run on the reference machine.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jspmhd  # noqa: E402
from jspmhd.problems import get_problem  # noqa: E402
from jspmhd.simulation import run  # noqa: E402


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--t-end", type=float, default=None)
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--no-output", action="store_true", help="do not write HDF5")
    args = ap.parse_args(argv)

    spec = get_problem("orszag-tang")
    t_end = spec.t_end if args.t_end is None else args.t_end
    start = time.perf_counter()
    particles, config = spec.setup(resolution=args.resolution)
    if args.dtype == "float32":
        particles, config = jspmhd.astype((particles, config), jnp.float32)
    setup = time.perf_counter() - start
    print(f"orszag-tang {args.resolution}^2 = {particles.n} particles, t_end = {t_end}, "
          f"{args.dtype}, {jax.devices()[0].platform}; setup {setup:.2f} s", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        out = None if args.no_output else pathlib.Path(tmp) / "orszag-tang.h5"
        start = time.perf_counter()
        _, diag = run(particles, config, t_end, output_every=t_end / 10.0, out=out,
                      problem=spec.name, progress=False, log=None)
        wall = time.perf_counter() - start
    stats = run.last_stats
    steps = stats["steps"]
    e = diag["total_energy"]
    result = dict(n=particles.n, setup_s=setup, wall_s=wall, compile_s=stats["compile_time"],
                  steps=steps, particle_steps_per_s=stats["particle_steps_per_second"],
                  energy_change=float((e[-1] - e[0]) / abs(e[0])))
    print(f"wall time (incl. compile) {wall:.2f} s, compile {result['compile_s']:.2f} s, "
          f"{steps} steps, {result['particle_steps_per_s']:.3g} particle-steps/s "
          f"(excl. compile), {1e3 * (wall - result['compile_s']) / max(steps, 1):.1f} ms/step; "
          f"relative total-energy change {result['energy_change']:.2e}")
    return result


if __name__ == "__main__":
    main()
