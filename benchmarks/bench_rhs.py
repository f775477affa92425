"""Time one full right-hand-side evaluation on the 2D 128x128 Orszag-Tang state.

One evaluation = neighbour-list rebuild, h and rho by Newton-Raphson, all derivatives
(`jspmhd.derivatives`, jit-compiled), float64, after compilation. Also times the autodiff
force of the Lagrangian (`jspmhd.lagrangian.accelerations`) on the same state.

    python benchmarks/bench_rhs.py [--resolution 128] [--repeats 20] [--evolve 0]
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp

import jspmhd
import jspmhd.equations as jeq
from jspmhd import lagrangian


def _time(fn, repeats):
    jax.block_until_ready(fn())  # compile + warm up
    best, total = float("inf"), 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        dt = time.perf_counter() - t0
        best, total = min(best, dt), total + dt
    return best, total / repeats


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-autodiff", action="store_true")
    args = ap.parse_args(argv)

    particles, config = jspmhd.problems.orszag_tang(resolution=args.resolution)
    rhs = eqx.filter_jit(jeq._derivatives)
    t0 = time.perf_counter()
    d = jax.block_until_ready(rhs(particles, config))
    compile_s = time.perf_counter() - t0
    nbr = float(jnp.mean(d.neighbours.count))
    best, mean = _time(lambda: rhs(particles, config), args.repeats)
    print(f"particles              {particles.n}")
    print(f"neighbours/particle    {nbr:.1f} (capacity {config.neighbours.max_neighbours})")
    print(f"compile (s)            {compile_s:.2f}")
    print(f"RHS ms/evaluation      best {best * 1e3:.1f}  mean {mean * 1e3:.1f}")
    if not args.no_autodiff:
        ideal = config.ideal()
        hand = eqx.filter_jit(jeq._derivatives)
        hbest, _ = _time(lambda: hand(particles, ideal).dvdt, args.repeats)
        abest, _ = _time(lambda: lagrangian.accelerations(particles, ideal), args.repeats)
        print(f"hand-coded (ideal) ms  {hbest * 1e3:.1f}")
        print(f"autodiff force ms      {abest * 1e3:.1f}  ratio {abest / hbest:.2f}")


if __name__ == "__main__":
    main()
