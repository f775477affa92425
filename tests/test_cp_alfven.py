"""The circularly polarised Alfven wave: setup, exact solution, CLI, second-order convergence."""

from __future__ import annotations

import numpy as np
import pytest

import jspmhd
from jspmhd.problems import (
    cp_alfven,
    cp_alfven_error,
    cp_alfven_exact,
    cp_alfven_geometry,
    cp_alfven_period,
    get_problem,
)
from jspmhd.simulation import simulate


@pytest.mark.parametrize("ndim", [1, 2, 3])
def test_geometry_is_one_wavelength_per_axis(ndim):
    """Right-handed orthonormal triad; k_hat . L_a e_a = 1 for every axis (the wave is
    periodic on the box, one wavelength per edge); the exact state repeats across the box."""
    lengths, k, e1, e2 = cp_alfven_geometry(ndim)
    triad = np.stack([k, e1, e2])
    np.testing.assert_allclose(triad @ triad.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(np.cross(k, e1), e2, atol=1e-15)
    np.testing.assert_allclose(lengths * k[:ndim], np.ones(ndim), rtol=1e-15)
    x = np.random.default_rng(1).uniform(0.0, 1.0, (50, ndim)) * lengths
    v0, B0 = cp_alfven_exact(x, 0.3)
    for a in range(ndim):
        v1, B1 = cp_alfven_exact(x + lengths[a] * np.eye(ndim)[a], 0.3)
        np.testing.assert_allclose(B1, B0, atol=1e-13)
        np.testing.assert_allclose(v1, v0, atol=1e-13)


def test_exact_solution_is_an_alfven_wave():
    """|B_perp| = A everywhere (uniform total pressure), v_perp = -B_perp / sqrt(rho) for the
    wave travelling along +k_hat, B_par = 1, and the state at t is the state at 0 shifted by
    v_A t = t along k_hat; after one period it returns; ``v_par = 1, direction = -1`` stands."""
    _, k, e1, e2 = cp_alfven_geometry(3)
    x = np.random.default_rng(2).uniform(0.0, 3.0, (40, 3))
    v, B = cp_alfven_exact(x, 0.0, rho0=4.0, B_par=2.0)
    np.testing.assert_allclose(np.hypot(B @ e1, B @ e2), 0.1, rtol=1e-14)
    np.testing.assert_allclose(B @ k, 2.0, rtol=1e-14)
    np.testing.assert_allclose(v, -(B - 2.0 * k) / 2.0, atol=1e-15)
    vt, Bt = cp_alfven_exact(x + 0.37 * k, 0.37)
    v0, B0 = cp_alfven_exact(x, 0.0)
    np.testing.assert_allclose(Bt, B0, atol=1e-14)
    np.testing.assert_allclose(vt, v0, atol=1e-14)
    np.testing.assert_allclose(cp_alfven_exact(x, cp_alfven_period())[1], B0, atol=1e-13)
    vs, Bs = cp_alfven_exact(x, 0.4, v_par=1.0, direction=-1)
    vs0, Bs0 = cp_alfven_exact(x, 0.0, v_par=1.0, direction=-1)
    np.testing.assert_allclose(Bs, Bs0, atol=1e-14)
    np.testing.assert_allclose(vs - k, (Bs - k), atol=1e-14)
    with pytest.raises(ValueError, match="does not move"):
        cp_alfven_period(v_par=1.0, direction=-1)


@pytest.mark.parametrize("ndim, counts", [(1, (8,)), (2, (18, 9)), (3, (24, 12, 12))])
def test_setup(ndim, counts):
    """Uniform lattice on the Gardiner & Stone box: solved density exactly rho0, P = 0.1, the
    fields equal to the exact solution at t = 0 (zero error), B_par = 1."""
    p, c = cp_alfven(8, ndim=ndim)
    assert p.n == int(np.prod(counts)) and c.box.periodic == (True,) * ndim
    np.testing.assert_allclose(np.asarray(c.box.size), cp_alfven_geometry(ndim)[0])
    np.testing.assert_allclose(np.asarray(p.rho), 1.0, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(p.pressure), 0.1, rtol=1e-9)
    assert c.borve_correction
    err = cp_alfven_error(p, 0.0)
    assert max(err.values()) < 1e-9, err
    assert get_problem("cp-alfven").t_end == cp_alfven_period() == 1.0


def test_bad_input_names_the_parameter():
    with pytest.raises(ValueError, match="ndim must be 1, 2 or 3, got 4"):
        cp_alfven(8, ndim=4)
    with pytest.raises(ValueError, match="resolution"):
        cp_alfven(4)
    with pytest.raises(ValueError, match="direction must be"):
        cp_alfven(8, direction=0)


def test_cli_sets_ndim(capsys, tmp_path):
    from jspmhd import io
    from jspmhd.cli import main

    out = tmp_path / "cp.h5"
    argv = ["run", "cp-alfven", "--set", "ndim=2", "--resolution", "8", "--t-end", "0.05",
            "--output-every", "0.05", "--out", str(out), "--no-plot", "--quiet"]
    assert main(argv) == 0
    data = io.read(out)
    assert data.attrs["ndim"] == 2 and data.attrs["problem"] == "cp-alfven"
    assert np.asarray(data.snapshots[-1]["x"]).shape == (162, 2)
    with pytest.raises(SystemExit):
        main(["run", "cp-alfven", "--set", "ndim=4", "--out", str(tmp_path / "no.h5")])
    assert "--set: ndim must be 1, 2 or 3, got 4" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# convergence: dissipation off (viscosity, resistivity, conductivity, tensile R), the Borve
# correction on, against the advected exact state


def _errors(ndim, resolution, t, **changes):
    base = jspmhd.Config(box=jspmhd.Box([0.0], [1.0])).ideal()
    p, c = cp_alfven(resolution, ndim=ndim, config=base, **changes)
    res = simulate(p, c, t, max_steps_per_output=5000)
    assert bool(res.complete) and not bool(res.overflow)
    return cp_alfven_error(res.particles, t)


def _ratios(errors, key):
    return [errors[i][key] / errors[i + 1][key] for i in range(len(errors) - 1)]


def test_converges_at_second_order_1d():
    """One period, 8 -> 16 -> 32 particles per wavelength (measured: 3.93, 4.01)."""
    errors = [_errors(1, n, 1.0) for n in (8, 16, 32)]
    for key in ("B_perp", "v_perp"):
        assert min(_ratios(errors, key)) >= 3.5, (key, errors)


def test_converges_at_second_order_2d_reduced():
    """2D, one period, 8 -> 16 (quintic kernel, see `test_converges_at_second_order_2d`;
    measured 3.74 for B_perp and v_perp)."""
    errors = [_errors(2, n, 1.0, kernel="quintic") for n in (8, 16)]
    for key in ("B_perp", "v_perp"):
        assert _ratios(errors, key)[0] >= 3.5, (key, errors)


@pytest.mark.slow
def test_converges_at_second_order_2d():
    """2D, one period, 8 -> 16 -> 32 particles per wavelength, quintic kernel (measured:
    3.74, 4.12; 4.51 from 32 to 64).

    With the M4 cubic spline the error stops falling at about 4.5e-3 (4.5% of the amplitude;
    ratios 4.90, 2.90, 0.86): the in-plane transverse velocity shears the lattice along the
    wave fronts by a strain of order A = 0.1 whatever the resolution, and the cubic's lattice
    (E0) error on the sheared lattice does not converge at fixed hfact; the residual is an
    elliptical (non-circular) part of the wave at k and its harmonics 2k, 3k. The quintic's
    floor is 15 times lower (2.8e-4).
    """
    errors = [_errors(2, n, 1.0, kernel="quintic") for n in (8, 16, 32)]
    for key in ("B_perp", "v_perp"):
        assert min(_ratios(errors, key)) >= 3.5, (key, errors)


@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["cubic", "quintic"])
def test_converges_at_second_order_3d(kernel):
    """3D (Gardiner & Stone 2008 box, 3456 / 27648 / 221184 particles), one period,
    8 -> 16 -> 32 particles per wavelength: ratio >= 3. Measured with the cubic spline: B_perp
    0.06563, 0.01583, 0.004102, ratios 4.15 and 3.86; v_perp 4.09, 4.03 (the 32 run takes 9
    min on two CPU cores; the 2D lattice-shear floor had predicted about 3.0 from 16 to 32).
    With the quintic: B_perp 0.1053, 0.02814, 0.006980, ratios 3.74 and 4.03; v_perp 3.74,
    4.02 (24 min).
    """
    errors = [_errors(3, n, 1.0, kernel=kernel) for n in (8, 16, 32)]
    for key in ("B_perp", "v_perp"):
        assert min(_ratios(errors, key)) >= 3.0, (key, errors)
