"""Memory per device of a sharded right-hand side, and what the devices exchange.

For each state and device count the right-hand side (`jspmhd.equations._derivatives`) is
compiled with the particles sharded over a 1D mesh, and XLA's memory analysis of the
compiled program gives the bytes one device holds (arguments, outputs, temporaries).

``--layout halo`` (default, what ``run(..., devices=N)`` does): the slab decomposition of
`jspmhd.sharding.decompose`, each device with its own slab and halos of H rows from the two
devices beside it, exchanged by ``ppermute`` (collective-permutes) three times per
evaluation (the state, then h / rho / Omega, then the switch values). ``--layout xla``: the
particle arrays sharded as they are and partitioned by XLA, which all-gathers the fields
that the neighbour gathers need (the halo is the whole state).

The bytes one device receives per evaluation are read from the program text
(collective-permute and all-gather results); the halo fraction is those bytes over the
device's own share of the state (in the halo layout 2H / (N / D) for one exchange of every
field; the later exchanges add a few fields).
Without a multi-device machine, run it on CPU devices:

    XLA_FLAGS=--xla_force_host_platform_device_count=8 \\
        python benchmarks/bench_sharding.py [--cases 2d:512,3d:64] [--devices 1,2,4,8] \\
        [--layout halo|xla] [--time]

``--time`` also times one evaluation on each mesh (CPU devices share the host's cores, so
those times say nothing about real devices).
"""

from __future__ import annotations

import argparse
import pathlib
import re
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

import jspmhd  # noqa: E402
import jspmhd.equations as jeq  # noqa: E402
from jspmhd.sharding import decompose, shard_particles  # noqa: E402

_BYTES = {"f64": 8, "f32": 4, "s32": 4, "u32": 4, "s64": 8, "u64": 8, "pred": 1, "s8": 1,
          "u8": 1, "f16": 2, "bf16": 2}


def state(case: str):
    """(particles, config) of a case "2d:N" (Orszag-Tang N^2) or "3d:N" (blast N^3)."""
    kind, size = case.split(":")
    n = int(size)
    if kind == "2d":
        p, c = jspmhd.problems.orszag_tang(resolution=n)
    elif kind == "3d":
        p, c = jspmhd.problems.blast_wave(ndim=3, resolution=n)
    else:
        raise ValueError(f"--cases: unknown kind {kind!r}; allowed: 2d, 3d")
    return p, jspmhd.ensure_neighbours(p, c).replace(checks="off")


def received_bytes(hlo: str) -> int:
    """Sum of the result sizes of the all-gathers and collective-permutes in a compiled
    program's text: the bytes one device receives (per device)."""
    total = 0
    for line in hlo.splitlines():
        op = next((o for o in ("all-gather", "collective-permute")
                   if f" {o}(" in line or f" {o}-start(" in line), None)
        if op is None:
            continue
        lhs = line.split("=", 1)[1] if "=" in line else line
        for dtype, dims in re.findall(r"(\w+)\[([\d,]*)\]", lhs.split(op)[0]):
            if dtype in _BYTES:
                total += _BYTES[dtype] * int(np.prod([int(d) for d in dims.split(",") if d]
                                                     or [1]))
    return total


def measure(particles, config, devices: int, timed: bool, layout: str = "halo") -> dict:
    halo = 0
    if layout == "halo" and devices > 1:
        sharded, config, _ = decompose(particles, config, devices)
        halo = config.decomposition.halo_rows
    else:
        sharded = shard_particles(particles, devices)
    dynamic, static = eqx.partition((sharded, config), eqx.is_array)
    fn = jax.jit(lambda d: jeq._derivatives(*eqx.combine(d, static)))
    t0 = time.perf_counter()
    compiled = fn.lower(dynamic).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    own = sum(a.nbytes for a in jax.tree.leaves(eqx.filter(particles, eqx.is_array))
              if a.ndim >= 1) / devices
    out = dict(devices=devices, compile_s=compile_s,
               argument=mem.argument_size_in_bytes, output=mem.output_size_in_bytes,
               temp=mem.temp_size_in_bytes, own_state=own,
               gathered=received_bytes(compiled.as_text()), halo_rows=halo)
    out["halo_fraction"] = out["gathered"] / own if own else 0.0
    if timed:
        jax.block_until_ready(compiled(dynamic))
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(dynamic))
        out["rhs_s"] = time.perf_counter() - t0
    return out


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="2d:512,3d:64")
    ap.add_argument("--devices", default="1,2,4,8")
    ap.add_argument("--layout", choices=("halo", "xla"), default="halo")
    ap.add_argument("--time", action="store_true")
    args = ap.parse_args(argv)
    counts = [int(d) for d in args.devices.split(",")]
    print(f"backend {jax.default_backend()}, {len(jax.devices())} device(s): "
          f"{jax.devices()[0].device_kind}; layout {args.layout}")
    if max(counts) > len(jax.devices()):
        raise SystemExit(f"--devices: {max(counts)} requested, {len(jax.devices())} available "
                         "(on CPU: XLA_FLAGS=--xla_force_host_platform_device_count=8)")
    rows = []
    print(f"{'case':>8} {'N':>9} {'dev':>4} {'args MB':>9} {'temp MB':>9} {'out MB':>8} "
          f"{'own MB':>8} {'received MB':>12} {'H rows':>7} {'halo':>6} {'compile s':>10}"
          + (f" {'rhs ms':>8}" if args.time else ""))
    for case in args.cases.split(","):
        particles, config = state(case)
        for d in counts:
            r = measure(particles, config, d, args.time, args.layout)
            r.update(case=case, n=particles.n)
            rows.append(r)
            mb = 1 / 2**20
            print(f"{case:>8} {particles.n:>9} {d:>4} {r['argument'] * mb:9.1f} "
                  f"{r['temp'] * mb:9.1f} {r['output'] * mb:8.1f} {r['own_state'] * mb:8.1f} "
                  f"{r['gathered'] * mb:12.1f} {r['halo_rows']:7d} {r['halo_fraction']:6.2f} "
                  f"{r['compile_s']:10.1f}" + (f" {r['rhs_s'] * 1e3:8.1f}" if args.time else ""),
                  flush=True)
    return rows


if __name__ == "__main__":
    main()
