"""Run by tests/test_sharding.py in a fresh process with several (host) devices.

    python tests/_sharded_check.py MODE OUTDIR [RESOLUTION T_END]   (RESOLUTION: not "quick")

MODE "devices": a run on one device and on every device (the slab decomposition with
halos), written to OUTDIR, and a restart of the sharded run on the devices; MODE "quick":
two steps of `simulate` on one device and on every device, with the particle arrays
partitioned by XLA and in the slab decomposition (`jspmhd.sharding.decompose`), the
decomposition's halo check, and the memory benchmark at a small size. Both add the gradient
of a loss through a short run, sharded and not, and print one JSON line of the comparisons.
MODE "process": one process of a multi-process run (jax.distributed), writing
OUTDIR/multi.h5 from process 0.
"""

import json
import os
import sys

mode, outdir = sys.argv[1], sys.argv[2]
resolution = int(sys.argv[3]) if len(sys.argv) > 3 else 32
t_end = float(sys.argv[4]) if len(sys.argv) > 4 else 0.01

if mode == "process":
    from jspmhd import sharding

    sharding.initialize()

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jspmhd  # noqa: E402

FIELDS = ("x", "v", "Brho", "energy", "h", "rho", "alpha", "alpha_B", "alpha_u")


def relative(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


n_dev = len(jax.devices())
report = {"devices": n_dev}


def loss(eps, particles, cfg):
    r = jspmhd.simulate(particles, cfg.replace(tensile_eps=eps), 0.004, n_steps=2)
    return jnp.sum(r.particles.v ** 2) + jnp.sum(r.particles.Brho ** 2), r.particles


grad = eqx.filter_jit(jax.value_and_grad(loss, has_aux=True))

if mode != "quick":
    p, c = jspmhd.problems.orszag_tang(resolution=resolution)
    if mode == "process":
        jspmhd.run(p, c, t_end, output_every=t_end / 2, out=os.path.join(outdir, "multi.h5"),
                   progress=False, log=None, devices=n_dev)
        sys.exit(0)
    c = jspmhd.ensure_neighbours(p, c).replace(checks="off")  # no host callbacks in programs
    (l1, final1), g1 = grad(jnp.asarray(0.5), p, c)
    (ln, finaln), gn = grad(jnp.asarray(0.5), jspmhd.sharding.shard_particles(p, n_dev), c)
    report["grad"] = [float(g1), float(gn)]
    report["loss"] = [float(l1), float(ln)]
    report["sharded"] = str(finaln.x.sharding)

if mode == "quick":
    # the slab decomposition with halos (what run(..., devices=N) uses), at 32^2 (slabs of
    # 8 columns on 4 devices), against one device on the same (slab-ordered) particles
    from jspmhd.equations import _derivatives

    p32, c32 = jspmhd.problems.orszag_tang(resolution=32)
    # (cells as narrow as the search allows, not the problem's headroom: each device's
    # grid then spans part of axis 0, see below)
    c32 = c32.replace(checks="off", neighbours=jspmhd.neighbours.size(
        p32.x, p32.h, c32.box, support=c32.kernel.support))
    ps, cs, order = jspmhd.sharding.decompose(p32, c32, n_dev)
    p1 = jax.tree.map(jnp.asarray, jspmhd.sharding.to_host(ps))
    report["halo_rows"] = cs.decomposition.halo_rows
    report["order_is_permutation"] = sorted(order.tolist()) == list(range(p32.n))

    (h1, fin1), k1 = grad(jnp.asarray(0.5), p1, c32)
    (hn, finn), kn = grad(jnp.asarray(0.5), ps, cs)
    # the same particles with the arrays partitioned by XLA (no decomposition), against the
    # same single-device reference
    (lx, finx), gx = grad(jnp.asarray(0.5), jspmhd.sharding.shard_particles(p1, n_dev), c32)
    report["grad"] = [float(k1), float(gx)]
    report["loss"] = [float(h1), float(lx)]
    report["sharded"] = str(finx.x.sharding)
    report["fields"] = {f: relative(getattr(finx, f), getattr(fin1, f)) for f in FIELDS}
    report["halo_grad"] = [float(k1), float(kn)]
    report["halo_loss"] = [float(h1), float(hn)]
    report["halo_sharded"] = str(finn.x.sharding)
    report["halo_fields"] = {f: relative(getattr(finn, f), getattr(fin1, f)) for f in FIELDS}
    rhs = eqx.filter_jit(_derivatives)
    d1, dn = rhs(p1, c32), rhs(ps, cs)
    report["halo_rhs"] = {f: relative(getattr(dn, f), getattr(d1, f))
                          for f in ("dvdt", "dBrhodt", "denergydt", "rho", "dt")}
    report["halo_ok"] = [bool(dn.overflow), float(dn.neighbours.max_halo_shortfall)]
    radius = c32.neighbours.radius_factor * float(np.max(np.asarray(p1.h)))
    report["halo_host_shortfall"] = jspmhd.sharding._shortfall(
        np.asarray(p1.x)[:, 0], n_dev, cs.decomposition.halo_rows, 1.0, True, radius)
    # the local rows of every device: its halos and own rows in increasing global order
    from jax.sharding import PartitionSpec as P

    from jspmhd._halo import SlabRows

    rows = SlabRows(axis_name="particles", devices=n_dev, n_own=p32.n // n_dev,
                    halo=cs.decomposition.halo_rows)
    ids = jnp.arange(p32.n)
    local = jax.shard_map(lambda a: (rows.extend(a), rows.own(rows.extend(a))),
                          mesh=cs.decomposition.mesh, in_specs=P("particles"),
                          out_specs=P("particles"))(ids)
    report["local_rows"] = np.asarray(local[0]).reshape(n_dev, -1).tolist()
    report["own_rows"] = bool(np.array_equal(np.asarray(local[1]), np.asarray(ids)))
    # a particle of the first device moved into the middle of the third one's slab: its
    # neighbours there are on a device the first does not see, and the list overflows
    x = np.asarray(p1.x).copy()
    x[0, 0] = float(np.median(x[2 * (p32.n // n_dev):3 * (p32.n // n_dev), 0]))
    moved = jspmhd.sharding.shard_particles(eqx.tree_at(lambda q: q.x, p1, jnp.asarray(x)),
                                            cs.decomposition.mesh)
    dm = rhs(moved, cs)
    report["halo_moved"] = [bool(dm.overflow), float(dm.neighbours.max_halo_shortfall)]
    # each device searches a grid over its own stretch of axis 0 (SlabRows.local_grid):
    # that grid's cells, and a grid too narrow for the rows, which is reported as a halo
    # shortfall (the particles to be re-sorted)
    import dataclasses
    import math

    dec = cs.decomposition
    n_cells = c32.neighbours.cells_per_axis[0]
    report["window"] = [dec.window, math.ceil(dec.window * n_cells) + 1, n_cells]
    narrow = cs.replace(decomposition=dataclasses.replace(dec, window=dec.window / 3))
    dw = rhs(ps, narrow)
    report["window_narrow"] = [bool(dw.overflow), float(dw.neighbours.max_halo_shortfall)]
    try:
        jspmhd.sharding.shard_particles(jax.tree.map(lambda a: a[1:], p32), n_dev, n=p32.n - 1)
    except ValueError as err:
        report["uneven"] = str(err)
    # the memory benchmark at toy size on these devices
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_sharding.py"
    spec = importlib.util.spec_from_file_location("bench_sharding", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    report["bench"] = bench.main(["--cases", "2d:8", "--devices", f"1,{n_dev}",
                                  "--layout", "xla"])
    report["bench_halo"] = bench.main(["--cases", "2d:32", "--devices", f"1,{n_dev}"])
    print(json.dumps(report))
    sys.exit(0)

finals, series = {}, {}
for d in (1, n_dev):
    out = os.path.join(outdir, f"run{d}.h5")
    finals[d], series[d] = jspmhd.run(p, c, t_end, output_every=t_end / 2, out=out,
                                      progress=False, log=None, devices=d)
report["sharded_run"] = str(finals[n_dev].x.sharding)
report["fields"] = {f: relative(getattr(finals[n_dev], f), getattr(finals[1], f))
                    for f in FIELDS}
report["steps"] = [int(series[d]["step"][-1]) for d in (1, n_dev)]
e = {d: series[d]["total_energy"] for d in (1, n_dev)}
report["energy_series"] = relative(e[n_dev], e[1])
report["energy_change"] = [float(abs(e[d][-1] / e[d][0] - 1)) for d in (1, n_dev)]
mom = {d: series[d]["momentum"] for d in (1, n_dev)}
report["momentum"] = [float(np.max(np.abs(mom[d]))) for d in (1, n_dev)]

# restart of the sharded run's middle snapshot, on the devices, to the same end
final_r, _ = jspmhd.resume(os.path.join(outdir, f"run{n_dev}.h5"), t_end, index=1,
                           out=os.path.join(outdir, "restart.h5"), progress=False, log=None,
                           devices=n_dev)
report["restart"] = {f: relative(getattr(final_r, f), getattr(finals[n_dev], f))
                     for f in FIELDS}

print(json.dumps(report))
