"""RHS time and particle-steps/s on whatever device JAX gives (CPU, one GPU), 2D and 3D.

For each case (2D N^2: a perturbed Orszag-Tang-like magnetised lattice; 3D N^3: a perturbed
periodic lattice with a uniform field and random velocities) and each dtype: the state is set
up and sized on the host, then one `jspmhd.derivatives` evaluation and one leapfrog step are
compiled and timed (best of ``--repeats``). Prints the device, and a table with the RHS time,
the step time, particle-steps/s (N / step time) and the peak device memory
(``memory_stats()["peak_bytes_in_use"]``, where the backend reports it).

    python benchmarks/bench_devices.py [--cases 2d:128,2d:512,2d:1024,3d:64,3d:128]
                                       [--dtypes float32,float64] [--repeats 10] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench_rhs import _time  # noqa: E402  (best of n after a warm-up call)

import jspmhd  # noqa: E402
from jspmhd.integrate import Leapfrog  # noqa: E402
from jspmhd.simulation import _pending_carry, _take_step, _unchecked  # noqa: E402

DEFAULT_CASES = "2d:128,2d:512,2d:1024,3d:64,3d:128"


def state(ndim: int, n: int, seed: int = 0):
    """A magnetised, moving, slightly disordered periodic state with n^ndim particles."""
    box = jspmhd.Box([0.0] * ndim, [1.0] * ndim, periodic=True)
    config = jspmhd.Config(box=box, **jspmhd.problems.MHD_DEFAULTS)
    x = jspmhd.lattice(box, n)
    rng = np.random.default_rng(seed)
    x = x + (0.05 / n) * rng.standard_normal(x.shape)
    k = 2 * np.pi * x
    v = np.zeros((len(x), 3))
    v[:, 0] = -np.sin(k[:, 1 % ndim])
    v[:, 1] = np.sin(k[:, 0])
    B = np.zeros((len(x), 3))
    B[:, 0] = -np.sin(k[:, 1 % ndim]) / np.sqrt(4 * np.pi)
    B[:, 1] = np.sin(2 * k[:, 0]) / np.sqrt(4 * np.pi)
    B[:, 2] = 0.1
    return jspmhd.make_particles(config, x, 1.0 / len(x), v=v, B=B, P=5.0 / (12 * np.pi))


def _peak_memory(device) -> int | None:
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    return None if not stats else int(stats.get("peak_bytes_in_use", 0)) or None


def measure(ndim: int, n: int, dtype: str, repeats: int) -> dict:
    particles, config = state(ndim, n)
    if dtype == "float32":
        particles, config = jspmhd.astype((particles, config), jnp.float32)
    config = _unchecked(config)  # as the run's chunks: no host callbacks in the step
    rhs = jax.jit(lambda p, c: jspmhd.equations._derivatives(p, c).dvdt)
    t_rhs = _time(lambda: rhs(particles, config), repeats)
    integrator = Leapfrog()
    step = jax.jit(lambda c, cfg: _take_step(integrator, cfg, c, c.rates.dt, c.t + c.rates.dt))
    # the step program does the initial evaluation of a pending state (one compile)
    carry = step(_pending_carry(integrator, particles, config, jnp.asarray(0.0),
                                jnp.asarray(0)), config)
    t_step = _time(lambda: step(carry, config).particles.x, repeats)
    device = jax.devices()[0]
    return {"case": f"{ndim}D {n}^{ndim}", "n": particles.n, "dtype": dtype,
            "rhs_ms": 1e3 * t_rhs, "step_ms": 1e3 * t_step,
            "particle_steps_per_s": particles.n / t_step,
            "peak_bytes": _peak_memory(device)}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=DEFAULT_CASES,
                    help="comma-separated ndim:n (2d:128 = 128^2, 3d:64 = 64^3)")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--json", default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    device = jax.devices()[0]
    print(f"device: {device.platform} {getattr(device, 'device_kind', '')} "
          f"({len(jax.devices())} device(s)); jax {jax.__version__}")
    rows = []
    print(f"{'case':>12} {'N':>9} {'dtype':>8} {'RHS (ms)':>10} {'step (ms)':>10} "
          f"{'particle-steps/s':>17} {'peak memory':>12}")
    for case in args.cases.split(","):
        dim, n = case.lower().split(":")
        ndim, n = int(dim.rstrip("d")), int(n)
        for dtype in args.dtypes.split(","):
            try:
                row = measure(ndim, n, dtype, args.repeats)
            except Exception as err:  # noqa: BLE001 - a case that does not fit is reported
                row = {"case": f"{ndim}D {n}^{ndim}", "n": n**ndim, "dtype": dtype,
                       "error": str(err).splitlines()[0][:120]}
                print(f"{row['case']:>12} {row['n']:>9} {dtype:>8}  failed: {row['error']}")
                rows.append(row)
                continue
            mem = "n/a" if row["peak_bytes"] is None else f"{row['peak_bytes'] / 2**30:.2f} GiB"
            print(f"{row['case']:>12} {row['n']:>9} {dtype:>8} {row['rhs_ms']:>10.2f} "
                  f"{row['step_ms']:>10.2f} {row['particle_steps_per_s']:>17.3g} {mem:>12}")
            rows.append(row)
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(
            {"device": f"{device.platform} {getattr(device, 'device_kind', '')}",
             "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
