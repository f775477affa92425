"""Run by tests/test_sharding.py in a fresh process with several (host) devices.

    python tests/_sharded_check.py MODE OUTDIR [RESOLUTION T_END]

MODE "devices": a run on one device and on every device, written to OUTDIR, and a restart
of the sharded run on the devices; MODE "quick": two steps of `simulate` on one device and on
every device. Both add the gradient of a loss through a short run, sharded and not, and
print one JSON line of the comparisons. MODE "process": one process of a multi-process run
(jax.distributed), writing OUTDIR/multi.h5 from process 0.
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

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jspmhd  # noqa: E402

FIELDS = ("x", "v", "Brho", "energy", "h", "rho", "alpha", "alpha_B", "alpha_u")


def relative(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


p, c = jspmhd.problems.orszag_tang(resolution=resolution)
if mode == "process":
    jspmhd.run(p, c, t_end, output_every=t_end / 2, out=os.path.join(outdir, "multi.h5"),
               progress=False, log=None, devices=len(jax.devices()))
    sys.exit(0)

n_dev = len(jax.devices())
report = {"devices": n_dev}
c = jspmhd.ensure_neighbours(p, c).replace(checks="off")  # no host callbacks in the programs


def loss(eps, particles):
    cfg = c.replace(tensile_eps=eps)
    r = jspmhd.simulate(particles, cfg, 0.004, n_steps=2)
    return jnp.sum(r.particles.v ** 2) + jnp.sum(r.particles.Brho ** 2), r.particles


grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
(l1, final1), g1 = grad(jnp.asarray(0.5), p)
(ln, finaln), gn = grad(jnp.asarray(0.5), jspmhd.sharding.shard_particles(p, n_dev))
report["grad"] = [float(g1), float(gn)]
report["loss"] = [float(l1), float(ln)]
report["sharded"] = str(finaln.x.sharding)
if mode == "quick":
    try:
        jspmhd.sharding.shard_particles(jax.tree.map(lambda a: a[1:], p), n_dev, n=p.n - 1)
    except ValueError as err:
        report["uneven"] = str(err)
    report["fields"] = {f: relative(getattr(finaln, f), getattr(final1, f)) for f in FIELDS}
    # the memory benchmark at toy size on these devices
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_sharding.py"
    spec = importlib.util.spec_from_file_location("bench_sharding", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    report["bench"] = bench.main(["--cases", "2d:8", "--devices", f"1,{n_dev}"])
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
