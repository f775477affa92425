"""Error measures, and reduced-resolution validation runs (Brio-Wu, a linear wave)."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

import jspmhd
from jspmhd import validation
from jspmhd.exact import mhd_riemann
from jspmhd.problems import brio_wu, linear_wave, linear_wave_period
from jspmhd.problems.brio_wu import BRIO_WU_GAMMA, BRIO_WU_LEFT, BRIO_WU_RESOLUTION, BRIO_WU_RIGHT


def _fake_1d(x, rho, **fields):
    n = len(x)
    v = np.zeros((n, 3))
    B = np.zeros((n, 3))
    for k, val in fields.items():
        if k.startswith("v"):
            v[:, "xyz".index(k[1])] = val
        if k.startswith("B"):
            B[:, "xyz".index(k[1])] = val
    return types.SimpleNamespace(
        x=np.asarray(x)[:, None], rho=np.asarray(rho), m=np.asarray(rho) * np.gradient(x),
        v=v, B=B, pressure=np.asarray(fields.get("P", np.ones(n))), fixed=np.zeros(n, bool),
        u=np.ones(n),
    )


def test_l1_error_1d_forms():
    x = np.linspace(-0.5, 0.5, 201)
    rho = 1.0 + 0.1 * x
    p = _fake_1d(x, rho, P=2.0 + x, vy=np.sin(x))
    exact = lambda xs: {"rho": 1.0 + 0.1 * xs, "P": 2.0 + xs, "vy": np.sin(xs)}  # noqa: E731
    err = validation.l1_error_1d(p, exact, fields=("rho", "P", "vy"))
    assert all(v < 1e-14 for v in err.values())
    # sampled arrays (linearly interpolated) and an offset of 0.01 in rho
    xs = np.linspace(-1, 1, 2001)
    err = validation.l1_error_1d(p, {"x": xs, "rho": 1.01 + 0.1 * xs}, fields=("rho",))
    assert err["rho"] == pytest.approx(0.01, rel=1e-9)
    err = validation.l1_error_1d(p, (xs, {"rho": 1.0 + 0.1 * xs}), fields=("rho",),
                                 x_range=(0.0, 0.45))
    assert err["rho"] < 1e-12
    with pytest.raises(ValueError):
        validation.l1_error_1d(p, exact, fields=("nope",))


def test_l1_error_against_reference_csv():
    """The shared reference table of the exact Brio-Wu solution agrees with jspmhd.exact."""
    from conftest import shared_reference

    data = np.loadtxt(shared_reference("briowu_exact_t0.1.csv"), delimiter=",", skiprows=1)
    ref = {"x": data[:, 0], "rho": data[:, 1], "P": data[:, 2], "vx": data[:, 3],
           "vy": data[:, 4], "By": data[:, 5]}
    x = np.linspace(-0.45, 0.45, 901)
    ex = mhd_riemann(BRIO_WU_LEFT, BRIO_WU_RIGHT, BRIO_WU_GAMMA, x, 0.1)
    p = _fake_1d(x, ex["rho"], P=ex["P"], vx=ex["vx"], vy=ex["vy"], By=ex["By"])
    err = validation.l1_error_1d(p, ref)
    assert max(err.values()) < 2e-3


def test_grid_l1_coarsens_the_reference():
    fine = np.arange(16.0).reshape(4, 4) + 1.0
    coarse = fine.reshape(2, 2, 2, 2).mean(axis=(1, 3))
    assert validation.grid_l1(coarse, fine) == 0.0
    assert validation.grid_l1(1.1 * coarse, coarse) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        validation.grid_l1(np.ones((3, 3)), np.ones((4, 4)))


def test_closest_pair_on_a_lattice():
    box = jspmhd.Box([0.0, 0.0], [1.0, 1.0], periodic=True)
    config = jspmhd.Config(box=box)
    n = 8
    x = jspmhd.lattice(box, n)
    h = np.full(len(x), 1.2 / n)
    p = types.SimpleNamespace(x=x, h=h, fixed=np.zeros(len(x), bool))
    assert validation.closest_pair(p, config) == pytest.approx(1 / 1.2)
    x2 = x.copy()
    x2[0] = x2[1] + [0.01 / n, 0.0]  # one close pair across nothing special
    p2 = types.SimpleNamespace(x=x2, h=h, fixed=np.zeros(len(x), bool))
    assert validation.closest_pair(p2, config) == pytest.approx(0.01 / 1.2)


def test_shock_radius_of_a_ring():
    box = jspmhd.Box([-0.5, -0.5], [0.5, 0.5], periodic=True)
    config = jspmhd.Config(box=box)
    n = 100
    x = jspmhd.lattice(box, n)
    r = np.linalg.norm(x, axis=-1)
    m = (1 + 3 * np.exp(-(((r - 0.3) / 0.02) ** 2))) / n**2
    p = types.SimpleNamespace(x=x, h=np.full(len(x), 1.2 / n), m=m, rho=m * n**2)
    out = validation.shock_radius(p, config)
    assert out["along"] == pytest.approx(0.3, abs=2e-3)
    assert out["across"] == pytest.approx(0.3, abs=2e-3)


def test_linear_wave_error_and_energy_error():
    p, _ = linear_wave("alfven", resolution=16, amplitude=1e-4)
    assert validation.linear_wave_error(p, p, 5 / 3) == 0.0
    import dataclasses

    q = dataclasses.replace(p, v=p.v + np.array([0.0, 1e-6, 0.0]))
    eps, parts = validation.linear_wave_error(q, p, 5 / 3, per_variable=True)
    assert parts["My"] == pytest.approx(1e-6, rel=1e-6)
    assert eps == pytest.approx(math.sqrt(sum(v**2 for v in parts.values())))
    diag = {"total_energy": np.array([1.0, 1.001, 0.998]), "valid": np.array([1, 1, 0], bool)}
    assert validation.energy_error(diag) == pytest.approx(1e-3)


# --------------------------------------------------------------------------------------
# reduced-resolution runs with the real integrator


def _run(particles, config, t_end):
    from jspmhd.simulation import simulate

    result = simulate(particles, config, t_end, max_steps_per_output=5000)
    assert not bool(result.overflow) and bool(result.complete)
    return result.particles


def _brio_wu_errors(resolution):
    p, c = brio_wu(resolution)
    pf = _run(p, c, 0.1)
    exact = lambda x: mhd_riemann(BRIO_WU_LEFT, BRIO_WU_RIGHT, BRIO_WU_GAMMA, x, 0.1)  # noqa: E731
    return validation.l1_error_1d(pf, exact)


def test_brio_wu_converges_at_low_resolution():
    """1/8 and 1/4 of the paper's resolution: loose bounds at 1/4 (measured there: rho 0.018,
    P 0.030, vx 0.066, vy 0.091, By 0.043) and every error falls with resolution."""
    coarse = _brio_wu_errors(BRIO_WU_RESOLUTION / 8)
    fine = _brio_wu_errors(BRIO_WU_RESOLUTION / 4)
    bounds = {"rho": 0.03, "P": 0.05, "vx": 0.1, "vy": 0.15, "By": 0.07}
    for k, bound in bounds.items():
        assert fine[k] < bound, (k, fine[k])
        assert fine[k] < 0.9 * coarse[k], (k, coarse[k], fine[k])


def _linear_wave_error(kind, resolution):
    base = jspmhd.Config(box=jspmhd.Box([0.0], [1.0])).ideal()
    p, c = linear_wave(kind, resolution=resolution, config=base)
    pf = _run(p, c, linear_wave_period(kind))
    return validation.linear_wave_error(pf, p, 5.0 / 3.0)


def test_linear_waves_converge_at_second_order():
    """Ideal equations, one period, 16 -> 32 particles per wavelength: the Alfven wave error
    falls by 3.95 (second order), the fast wave by 3.2 (measured; 3.8 from 32 to 64)."""
    alfven = [_linear_wave_error("alfven", n) for n in (16, 32)]
    fast = [_linear_wave_error("fast", n) for n in (16, 32)]
    assert alfven[0] / alfven[1] > 3.5
    assert fast[0] / fast[1] > 3.0
    assert alfven[1] < 1e-5 and fast[1] < 1e-5


@pytest.mark.slow
def test_brio_wu_full_resolution():
    """The paper's resolution: with the current engine the errors are above ndspmhd's for rho
    and P (see benchmarks/validate.py); loose bounds here."""
    err = _brio_wu_errors(BRIO_WU_RESOLUTION)
    ndspmhd = {"rho": 0.0075, "P": 0.0116, "vx": 0.0266, "vy": 0.0383, "By": 0.0193}
    for k, ref in ndspmhd.items():
        assert err[k] < 3.0 * ref, (k, err[k])
