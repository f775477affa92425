"""Time the right-hand side on Orszag-Tang (or a snapshot of any run), stage by stage.

One evaluation = neighbour-list build, h and rho by Newton-Raphson, the gradient pass (div v,
grad B, ... for the switches), the force pass (momentum, induction, energy, tensile,
dissipation, signal speeds). Each stage is compiled on its own and timed after compilation
(best of ``--repeats``), then the whole `jspmhd.equations.derivatives` and one leapfrog step
(integrator and diagnostics included). Also the autodiff force of the Lagrangian.

    python benchmarks/bench_rhs.py [--resolution 128] [--repeats 20] [--state RUN.h5]
                                   [--snapshot -1] [--problem NAME] [--dtype float64]
                                   [--scaling 64,128,256,512]

``--state`` times a snapshot of a run file (e.g. the last one of ``jspmhd run orszag-tang``,
after the neighbour re-allocations of the run), with the capacities stored in it;
``--problem NAME`` the initial state of a registered problem at its default size (e.g.
``rotor``).
``--scaling`` prints the RHS time for several resolutions and the log-log slope.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jspmhd  # noqa: E402
import jspmhd.equations as jeq  # noqa: E402
from jspmhd import lagrangian  # noqa: E402
from jspmhd import neighbours as nb  # noqa: E402
from jspmhd.density import density_on_list  # noqa: E402
from jspmhd.integrate import Leapfrog  # noqa: E402
from jspmhd.simulation import _pending_carry, _take_step  # noqa: E402


def _time(fn, repeats):
    jax.block_until_ready(fn())  # compile + warm up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def _state(args):
    if args.state:
        from jspmhd import io

        particles, config = io.load_particles(args.state, args.snapshot)
        label = f"{args.state} snapshot {args.snapshot}"
    elif getattr(args, "problem", None):
        particles, config = jspmhd.problems.get_problem(args.problem).setup()
        label = f"{args.problem} initial state (default size)"
    else:
        particles, config = jspmhd.problems.orszag_tang(resolution=args.resolution)
        label = f"orszag-tang {args.resolution}^2 initial state"
    if args.dtype == "float32":
        particles, config = jspmhd.astype((particles, config), jnp.float32)
    return particles, config, label


def stages(particles, config) -> dict:
    """The cumulative stages of one evaluation, each a program of its own, as
    {name: (function, arguments)}: the neighbour build ("build"), the build with the h solve
    and the equation of state ("solved"), with the gradient pass ("to_gradients"), and the
    whole right-hand side ("rhs"); a stage's share is its difference to the one before."""
    cap = config.neighbours
    return {
        "build": (lambda x, h: nb.build(cap, x, h, config.box), (particles.x, particles.h)),
        "solved": (jeq._solved_state, (particles, config)),
        "to_gradients": (lambda p, c: jeq._gradient_pass(p, c, jeq._solved_state(p, c)),
                         (particles, config)),
        "rhs": (jeq._derivatives, (particles, config)),
    }


def breakdown(particles, config, repeats) -> dict:
    """Per-stage times (s) of one evaluation, and the count statistics."""
    fns = {name: eqx.filter_jit(fn) for name, (fn, _) in stages(particles, config).items()}
    build = fns["build"]
    nl = build(particles.x, particles.h)
    dense = nl.dense()
    dens = eqx.filter_jit(lambda x, m, idx, h: density_on_list(x, m, idx, h, config)[2])
    d = dens(particles.x, particles.m, dense, particles.h)
    rhs = fns["rhs"]
    t0 = time.perf_counter()
    full = jax.block_until_ready(rhs(particles, config))
    compile_s = time.perf_counter() - t0
    solved = fns["solved"]
    to_gradients = fns["to_gradients"]
    integrator = Leapfrog()
    step = eqx.filter_jit(lambda c: _take_step(integrator, config, c, c.rates.dt,
                                               c.t + c.rates.dt))
    # the step program does the initial evaluation of a pending state (one compile)
    carry = step(_pending_carry(integrator, particles, config,
                                jnp.asarray(0.0, particles.x.dtype), 0))
    out = dict(
        n=particles.n, compile=compile_s,
        build=_time(lambda: build(particles.x, particles.h), repeats),
        density=_time(lambda: dens(particles.x, particles.m, dense, particles.h), repeats),
        solved=_time(lambda: solved(particles, config), repeats),
        to_gradients=_time(lambda: to_gradients(particles, config), repeats),
        rhs=_time(lambda: rhs(particles, config), repeats),
        step=_time(lambda: step(carry), repeats),
        iterations=int(d.info[0]), mean_count=float(jnp.mean(nl.count)),
        max_count=int(nl.max_count), heavy=int(nl.max_tail_rows), capacity=config.neighbours,
        overflow=bool(full.overflow),
    )
    out["gradients"] = out["to_gradients"] - out["solved"]
    out["forces"] = out["rhs"] - out["to_gradients"]
    out["integrator"] = out["step"] - out["rhs"]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--state", default=None, help="a run file (HDF5) to take the state from")
    ap.add_argument("--snapshot", type=int, default=-1)
    ap.add_argument("--problem", default=None,
                    help="a registered problem's initial state at its default size")
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--no-autodiff", action="store_true")
    ap.add_argument("--scaling", default=None, help="comma-separated resolutions")
    ap.add_argument("--block-size", type=int, default=None,
                    help="rows per block of the pair passes (Config.block_size)")
    args = ap.parse_args(argv)

    print(f"device                 {jax.devices()[0].device_kind} ({jax.default_backend()})")
    if args.scaling:
        res = [int(r) for r in args.scaling.split(",")]
        times = []
        rhs = eqx.filter_jit(jeq._derivatives)
        for r in res:
            p, c = jspmhd.problems.orszag_tang(resolution=r)
            if args.dtype == "float32":
                p, c = jspmhd.astype((p, c), jnp.float32)
            times.append(_time(lambda p=p, c=c: rhs(p, c), args.repeats))
            print(f"{r:4d}^2 = {p.n:8d} particles: RHS {times[-1] * 1e3:9.2f} ms "
                  f"({times[-1] / p.n * 1e6:.3f} us/particle)", flush=True)
        if len(res) > 1:
            slope = (math.log(times[-1]) - math.log(times[0])) / (
                math.log(res[-1] ** 2) - math.log(res[0] ** 2))
            print(f"log-log slope of RHS time vs N ({res[0]}^2 to {res[-1]}^2): {slope:.3f}")
        return

    particles, config, label = _state(args)
    if args.block_size is not None:
        config = config.replace(block_size=args.block_size)
    b = breakdown(particles, config, args.repeats)
    cap = b["capacity"]
    print(f"state                  {label}, {b['n']} particles, {args.dtype}")
    print(f"neighbours/particle    mean {b['mean_count']:.1f}, max {b['max_count']}, "
          f"{b['heavy']} above the row width; capacity {cap.max_neighbours} + "
          f"{cap.tail_rows} tail rows of {cap.tail_neighbours}, cells "
          f"{'x'.join(map(str, cap.cells_per_axis))} of <= {cap.cell_capacity}")
    print(f"compile RHS (s)        {b['compile']:.2f}")
    for key, what in (("build", "neighbour build"), ("density", "density / h solve"),
                      ("solved", "build + density + EOS"),
                      ("gradients", "gradient pass + switches"), ("forces", "force pass"),
                      ("rhs", "RHS total"), ("integrator", "integrator + diagnostics"),
                      ("step", "one leapfrog step")):
        extra = f"  ({b['iterations']} Newton iteration(s))" if key == "density" else ""
        print(f"{what:<24} {b[key] * 1e3:8.2f} ms{extra}")
    if not args.no_autodiff:
        ideal = config.ideal()
        hand = eqx.filter_jit(jeq._derivatives)
        hbest = _time(lambda: hand(particles, ideal).dvdt, args.repeats)
        abest = _time(lambda: lagrangian.accelerations(particles, ideal), args.repeats)
        print(f"hand-coded (ideal) ms    {hbest * 1e3:8.2f}")
        print(f"autodiff force ms        {abest * 1e3:8.2f}  ratio {abest / hbest:.2f}")
    return b


if __name__ == "__main__":
    main()
