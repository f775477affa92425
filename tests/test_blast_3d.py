"""The 3D MHD blast wave (``blast-wave --set ndim=3`` / ``blast-wave-3d``): symmetry, energy
conservation and the field's imprint on the flow."""

from __future__ import annotations

import os
import subprocess
import sys
import types

import numpy as np
import pytest

from jspmhd import validation
from jspmhd.problems import get_problem
from jspmhd.simulation import run


def _blast(resolution, t_end, radius):
    """Run ``blast-wave`` with ``ndim=3`` to ``t_end``; return (initial, final particles,
    diagnostics)."""
    p, c = get_problem("blast-wave").setup(resolution=resolution, ndim=3, radius=radius)
    q, diag = run(p, c, t_end, progress=False, log=None)
    return p, q, diag


_OPTIMISED_RUN = """
import sys
import numpy as np
from jspmhd.problems import get_problem
from jspmhd.simulation import run
resolution, t_end, radius = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
out = sys.argv[4]
p, c = get_problem("blast-wave").setup(resolution=resolution, ndim=3, radius=radius)
q, diag = run(p, c, t_end, progress=False, log=None)
np.savez(out, x0=np.asarray(p.x), x=np.asarray(q.x), v=np.asarray(q.v), rho=np.asarray(q.rho),
         Brho=np.asarray(q.Brho), pressure=np.asarray(q.pressure),
         **{"diag_" + k: np.asarray(v) for k, v in diag.items()})
"""


def _blast_optimised(resolution, t_end, radius, tmp_path):
    """`_blast` in a fresh interpreter whose programs are compiled as users' are, with
    LLVM's optimisations (the tests compile without them, see conftest.py). Unoptimised,
    XLA's CPU backend was seen to miscompute the resistive pair sum of 4 of 32^3 particles
    in this run (dB/dt off by 2.3e-2 in y and z, the same program at optimisation levels 1
    and 3 agreeing to 1e-13 and mirror-symmetric; the blocks' size decides which state hits
    it), which broke the mirror symmetry checked here. Returns what `_blast` does, as plain
    namespaces of numpy arrays."""
    out = tmp_path / "blast.npz"
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_backend_optimization_level"))
    subprocess.run([sys.executable, "-c", _OPTIMISED_RUN, str(resolution), str(t_end),
                    str(radius), str(out)], check=True, env=env, timeout=3600)
    data = np.load(out)
    p = types.SimpleNamespace(x=data["x0"], n=data["x0"].shape[0])
    q = types.SimpleNamespace(**{k: data[k] for k in ("x", "v", "rho", "Brho", "pressure")})
    diag = {k[5:]: data[k] for k in data.files if k.startswith("diag_")}
    return p, q, diag


def _symmetry_errors(p, q, resolution):
    """Largest differences between the final state and its images under the box's symmetries
    that keep B = (B0, 0, 0): the reflections x -> -x, y -> -y, z -> -z and the swap y <-> z.
    v is a polar vector; B is mapped so that the initial field is invariant (the equations
    are even in B): B -> (Bx, -By, -Bz) for x -> -x, the reflection itself for y and z.
    Returns dict name -> (x, v, B, rho) errors."""
    x0 = np.asarray(p.x)
    x, v, rho = np.asarray(q.x), np.asarray(q.v), np.asarray(q.rho)
    B = np.asarray(q.Brho) * rho[:, None]
    cell = np.round((x0 + 0.5) * resolution - 0.5).astype(int)
    shape = (resolution,) * 3
    where = np.empty(p.n, int)
    where[np.ravel_multi_index(cell.T, shape)] = np.arange(p.n)
    out = {}
    maps = []
    for a in range(3):
        R = np.eye(3)
        R[a, a] = -1.0
        maps.append((f"reflect {'xyz'[a]}", lambda c, a=a: np.where(np.arange(3) == a,
                                                                   resolution - 1 - c, c),
                     R, R, -R if a == 0 else R))
    S = np.eye(3)[[0, 2, 1]]
    maps.append(("swap yz", lambda c: c[:, [0, 2, 1]], S, S, S))
    for name, cmap, Rx, Rv, RB in maps:
        j = where[np.ravel_multi_index(cmap(cell).T, shape)]
        dx = (x[j] @ Rx.T - x + 0.5) % 1.0 - 0.5  # periodic cube [-0.5, 0.5)^3
        out[name] = (np.max(np.abs(dx)), np.max(np.abs(v[j] @ Rv.T - v)),
                     np.max(np.abs(B[j] @ RB.T - B)), np.max(np.abs(rho[j] - rho)))
    return out


def _along_across(q, resolution):
    """Peak density and peak |v| on the x axis (along B) and the y axis (across B), and the
    largest |x|, |y| of the shocked gas (P > 1.5)."""
    x, v, rho, P = (np.asarray(a) for a in (q.x, q.v, q.rho, q.pressure))
    d = 1.0 / resolution
    res = {}
    for a, name in ((0, "along"), (1, "across")):
        on = np.all(np.abs(np.delete(x, a, axis=1)) < d, axis=1)
        res[name] = (float(np.max(rho[on])), float(np.max(np.abs(v[on, a]))),
                     float(np.max(np.abs(x[P > 1.5, a]))))
    return res


def test_blast_wave_ndim3_from_the_registry_is_symmetric():
    """``blast-wave`` with ``ndim=3`` (the CLI's ``--set ndim=3``) at 10^3 for a few steps:
    the state keeps the mirror symmetries of the setup to round-off, and the total energy
    too (the reduced form of the validation below)."""
    spec = get_problem("blast-wave")
    assert spec.ndim is None and spec.parameters["ndim"] == 2
    p, q, diag = _blast(10, 2e-3, 0.2)
    assert q.x.shape == (1000, 3) and len(diag["time"]) > 3
    assert float(np.max(np.abs(np.asarray(q.v)))) > 1.0  # it has moved
    for name, errs in _symmetry_errors(p, q, 10).items():
        assert max(errs) < 1e-10, (name, errs)
    assert validation.energy_error(diag) < 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("resolution", [32, 64])
def test_blast_wave_3d_validation(resolution, tmp_path):
    """``resolution``^3 particles (32^3 = 32 768; 64^3 = 262 144, the validation size) to the
    default t_end = 0.02, radius 0.1 (`blast_wave_3d`'s, with the problem's Cullen & Dehnen
    viscosity switch; measured at 16^3, 24^3, 32^3):

    * mirror symmetry of the box (x, y, z reflections, y <-> z) to 1e-8 (measured 4e-15,
      2.5e-14, 4.1e-14);
    * total energy (total energy equation; in 3D the problem takes the Borve term's work
      from u, ``borve_energy="conservative"``) to round-off, 1e-12 (measured 4.2e-16 at 32^3
      and 64^3; with the work kept in e it was 1.0e-3, 4.1e-4, 2.3e-4 at 16^3-32^3 and
      1.04e-3 at 64^3, which failed the 1e-3 this test then asked for);
    * the field channels the flow: along B the peak speed is at least 5% above that across B
      and the density peak higher (measured 1.09 and density 1.963 / 1.733 at 32^3, 1.16 and
      2.683 / 2.087 at 64^3; with the work in e 1.09, 1.953 / 1.729 and 1.15, 2.630 / 2.085),
      while the outer (fast) shock is almost round: the shocked gas (P > 1.5) reaches as far
      along as across B to 5% (measured 0.997 at both sizes).

    The run is compiled with LLVM's optimisations, in a subprocess (`_blast_optimised`).
    32^3 runs in 90-140 s on two CPU cores (44 steps). The neighbour list's cells are as
    wide as the largest h (in the evacuated hot bubble), so after its re-allocation every
    particle tests ~27 x 500 candidates: the build used to ask for 51 GB at 64^3 (26 GB at
    48^3, `blast_wave_3d`'s default size) and ran out of memory; its distance test now runs
    in blocks of rows (48^3 past the re-allocation: 2 GB resident, ~7 s per step), so 64^3
    fits: 7 min here, 80 steps, symmetry 3.1e-13.
    """
    p, q, diag = _blast_optimised(resolution, 0.02, 0.1, tmp_path)
    for name, errs in _symmetry_errors(p, q, resolution).items():
        assert max(errs) < 1e-8, (name, errs)
    assert validation.energy_error(diag) < 1e-12
    m = _along_across(q, resolution)
    (rho_par, v_par, r_par), (rho_perp, v_perp, r_perp) = m["along"], m["across"]
    assert v_par > 1.05 * v_perp and rho_par > rho_perp, m
    assert abs(r_par / r_perp - 1.0) < 0.05, m
