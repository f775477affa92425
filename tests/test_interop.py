"""The sarracen / Phantom hand-off: a state round-trips, and sarracen renders it as we do."""

from __future__ import annotations

import numpy as np
import pytest

import jspmhd
from jspmhd import interop, io, problems
from jspmhd.render import render_grid

sarracen = pytest.importorskip("sarracen")


def _state3d():
    box = jspmhd.Box([0.0] * 3, [1.0] * 3, periodic=(True, True, False))
    cfg = jspmhd.Config(box=box, hfact=1.2, eos=jspmhd.IdealGas(5.0 / 3.0))
    x = jspmhd.lattice(box, 8)
    rng = np.random.default_rng(3)
    x = x + 0.02 * rng.standard_normal(x.shape)
    x[:, 2] = np.clip(x[:, 2], 0.02, 0.98)
    v = 0.1 * rng.standard_normal((len(x), 3))
    B = np.array([0.3, 0.1, 0.2]) + 0.05 * rng.standard_normal((len(x), 3))
    u = 1.0 + 0.1 * rng.random(len(x))
    return jspmhd.make_particles(cfg, x, 1.0 / len(x), v=v, B=B, u=u)


def test_phantom_dump_round_trip(tmp_path):
    p, cfg = _state3d()
    dump = tmp_path / "dump_00000"
    interop.write_phantom(dump, p, cfg, time=0.25)
    # sarracen reads back the same fields
    sdf = sarracen.read_phantom(str(dump))
    np.testing.assert_array_equal(sdf["x"].to_numpy(), np.asarray(p.x)[:, 0])
    np.testing.assert_array_equal(sdf["Bz"].to_numpy(), np.asarray(p.B)[:, 2])
    np.testing.assert_array_equal(sdf["h"].to_numpy(), np.asarray(p.h))
    assert sdf.params["time"] == 0.25 and sdf.params["hfact"] == 1.2
    # and it becomes Particles + Config again: same box, fields; h and rho re-solved agree
    q, cfg2 = interop.read_phantom(dump)
    assert cfg2.box.periodic == cfg.box.periodic and q.ndim == 3
    np.testing.assert_array_equal(np.asarray(cfg2.box.upper), np.asarray(cfg.box.upper))
    assert float(cfg2.hfact) == 1.2 and float(cfg2.eos.gamma) == pytest.approx(5.0 / 3.0)
    for name in ("x", "v", "m"):
        np.testing.assert_array_equal(np.asarray(getattr(q, name)), np.asarray(getattr(p, name)))
    np.testing.assert_allclose(np.asarray(q.B), np.asarray(p.B), rtol=1e-7)
    np.testing.assert_allclose(np.asarray(q.u), np.asarray(p.u), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(q.h), np.asarray(p.h), rtol=1e-7)
    np.testing.assert_allclose(np.asarray(q.rho), np.asarray(p.rho), rtol=1e-7)


def test_phantom_refuses_unequal_masses(tmp_path):
    p, cfg = _state3d()
    p = jspmhd.Particles(**{**{f: getattr(p, f) for f in ("x", "v", "Brho", "energy", "h",
                                                         "rho", "alpha", "alpha_B", "alpha_u",
                                                         "pressure", "fixed")},
                            "m": p.m.at[0].multiply(2.0)}, energy_variable=p.energy_variable)
    with pytest.raises(ValueError, match="one mass per particle type"):
        interop.write_phantom(tmp_path / "d", p, cfg)


def test_snapshot_renders_in_sarracen_as_in_jspmhd(tmp_path):
    p, cfg = problems.orszag_tang(resolution=32)
    path = tmp_path / "ot.h5"
    jspmhd.run(p, cfg, 0.01, out=path, log=None, progress=False)
    sdf = interop.snapshot_to_sarracen(path)
    assert {"x", "y", "h", "rho", "vx", "By", "u", "divB"} <= set(sdf.columns)
    assert sdf.params["mass"] == float(p.m[0]) and sdf.params["hfact"] == float(cfg.hfact)
    assert isinstance(sdf.kernel, sarracen.kernels.CubicSplineKernel)
    assert sdf.params["time"] == pytest.approx(0.01)
    # sarracen's interpolation of rho (its kernel, our mass, rho and h) against our render,
    # away from the periodic edges (sarracen does not wrap)
    s = io.read_snapshot(path)
    nx = 32
    ours, _ = render_grid(s, field="rho", box=cfg.box, nx=nx, normalise=False)
    theirs = sarracen.interpolate_2d(sdf, "rho", x_pixels=nx, y_pixels=nx, xlim=(0.0, 1.0),
                                     ylim=(0.0, 1.0), normalize=False)
    inner = slice(4, nx - 4)
    np.testing.assert_allclose(np.asarray(theirs)[inner, inner],
                               np.asarray(ours)[inner, inner], rtol=1e-6)


def test_from_sarracen_needs_a_mass():
    sdf = sarracen.SarracenDataFrame({"x": [0.1, 0.2], "y": [0.1, 0.2], "z": [0.0, 0.0],
                                      "h": [0.1, 0.1], "u": [1.0, 1.0]})
    with pytest.raises(ValueError, match="no mass"):
        interop.from_sarracen(sdf)
