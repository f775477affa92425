"""Hyperbolic/parabolic divergence cleaning (`jspmhd.cleaning`): exact energy exchange by jvp,
the parabolic dissipation, momentum, cleaning of a divergence blob, snapshots and restart."""

from __future__ import annotations

import dataclasses
import shutil

import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_state

import jspmhd
import jspmhd.equations as jd
from jspmhd import io, lagrangian
from jspmhd.cleaning import cleaning_dissipation
from jspmhd.integrate import Leapfrog
from jspmhd.simulation import resume, run

TOL = 1e-12


def _with_psi(p, seed=1):
    rng = np.random.default_rng(seed)
    return dataclasses.replace(p, psi=jnp.asarray(rng.normal(size=p.n)))


@pytest.fixture(scope="module", params=[1, 2, 3], ids=lambda n: f"{n}D")
def state(request):
    p, cfg = random_state(request.param, seed=50 + request.param)
    return _with_psi(p), cfg


def _rate(p, cfg):
    return {k: float(v) for k, v in lagrangian.total_energy_rate(p, cfg).items()}


def test_hyperbolic_part_conserves_energy_and_parabolic_part_dissipates(state):
    """Cleaning only (every other non-ideal term off): d(E + E_psi)/dt by jvp is 0 to
    round-off with sigma = 0, and equals sum m psi (dpsi/dt)_decay / rho < 0 with sigma = 1.
    E_psi = sum m (psi/c_h)^2 / (2 rho); sigma is a leaf, so both share one compilation."""
    p, cfg = state
    clean = cfg.ideal().replace(cleaning="hyperbolic")
    d = jspmhd.derivatives(p, clean.replace(cleaning_sigma=0.0))
    # the exchange is not small: the cleaning part of the energy rate is O(1) of the scale
    rates = _rate(p, clean.replace(cleaning_sigma=0.0))
    exchange = float(jnp.sum(p.m * jnp.abs(p.psi * d.dpsidt) / d.rho))
    assert exchange / rates["scale"] > 0.05
    assert abs(rates["total_energy_rate"]) < TOL
    assert rates["cleaning_decay"] == 0.0
    rates = _rate(p, clean.replace(cleaning_sigma=1.0))
    assert rates["cleaning_decay"] < -1e-2
    assert abs(rates["total_energy_rate"] - rates["cleaning_decay"]) < TOL


def test_heating_option_conserves_energy():
    """cleaning_heating: the parabolic loss goes into u, so d(E + E_psi)/dt = 0 and the
    heating is >= 0 particle by particle."""
    p, cfg = random_state(2, seed=54)
    p = _with_psi(p)
    cfg = cfg.ideal().replace(cleaning="hyperbolic", cleaning_heating=True)
    rates = _rate(p, cfg)
    assert rates["cleaning_decay"] < -1e-2
    assert abs(rates["total_energy_rate"]) < TOL
    d = jspmhd.derivatives(p, cfg)
    assert float(jnp.min(d.dudt_dissipation)) >= 0.0 and float(jnp.max(d.dudt_dissipation)) > 0


def test_all_terms_on_energy_and_momentum(state):
    """With dissipation on as well, the only energy change is the parabolic one (the tensile
    correction off: its work is a separate, known source), and momentum is conserved."""
    p, cfg = state
    cfg = cfg.replace(cleaning="hyperbolic", tensile_eps=0.0)
    rates = _rate(p, cfg)
    assert abs(rates["total_energy_rate"] - rates["cleaning_decay"]) < TOL
    d = jspmhd.derivatives(p, cfg.replace(tensile_eps=0.8))
    m = p.m[:, None]
    assert float(jnp.max(jnp.abs(jnp.sum(m * d.dvdt, 0))) / jnp.sum(m * jnp.abs(d.dvdt))) < TOL


def test_a_non_conjugate_operator_is_caught(monkeypatch):
    """The check can fail: a grad psi whose psi_b part is off by 1e-6 breaks the exchange."""
    p, cfg = random_state(2, seed=52)
    p = _with_psi(p)
    cfg = cfg.ideal().replace(cleaning="hyperbolic", cleaning_sigma=0.0)
    original = jd.cleaning_induction

    def perturbed(m_b, psi_a, psi_b, *args):
        return original(m_b, psi_a, psi_b * (1.0 + 1e-6), *args)

    monkeypatch.setattr(jd, "cleaning_induction", perturbed)
    fresh = eqx.filter_jit(lambda q, c: lagrangian._energy_rates(q, c, jd._derivatives(q, c)))
    rate = float(fresh(p, cfg)["total_energy_rate"])
    assert abs(rate) > 100 * TOL


def test_off_by_default_and_time_step():
    p, cfg = random_state(1, seed=53)
    assert cfg.cleaning == "none"
    q = _with_psi(p)
    d0, d1 = jspmhd.derivatives(p, cfg), jspmhd.derivatives(q, cfg)
    np.testing.assert_array_equal(d0.dBrhodt, d1.dBrhodt)  # psi is inert without cleaning
    assert float(jnp.max(jnp.abs(d1.dpsidt))) == 0.0
    # c_h = overclean * fast speed enters the signal speed of the time step
    on = cfg.replace(cleaning="hyperbolic")
    d2 = jspmhd.derivatives(q, on)
    np.testing.assert_allclose(float(d2.dt), float(d0.dt), rtol=1e-14)  # c_h = c_f: no change
    d3 = jspmhd.derivatives(q, on.replace(cleaning_overclean=4.0))
    np.testing.assert_allclose(d3.cleaning_speed, 4.0 * d2.cleaning_speed, rtol=1e-14)
    bound = float(jnp.min(cfg.courant * d3.h / d3.cleaning_speed))
    assert float(d3.dt) <= bound * (1 + 1e-12) and bound < float(d0.dt)
    d4 = jspmhd.derivatives(q, on.replace(cleaning_speed="global"))
    np.testing.assert_array_equal(d4.cleaning_speed, jnp.max(d2.cleaning_speed))


def test_bad_settings_name_the_parameter():
    box = jspmhd.Box([0.0], [1.0])
    with pytest.raises(ValueError, match="cleaning: got 'parabolic'; allowed"):
        jspmhd.Config(box=box, cleaning="parabolic")
    with pytest.raises(ValueError, match="cleaning_sigma"):
        jspmhd.Config(box=box).replace(cleaning_sigma=-1.0)
    with pytest.raises(ValueError, match="cleaning_speed: got 'max'; allowed"):
        jspmhd.Config(box=box, cleaning_speed="max")
    with pytest.raises(ValueError, match="cleaning_overclean"):
        jspmhd.Config(box=box).replace(cleaning_overclean=0.0)


def _divergence_blob(n):
    """Tricco & Price (2012) / Dedner et al. (2002): B_x = b(r) = ((r/r0)^8 - 2 (r/r0)^4 + 1)
    / sqrt(4 pi) for r < r0 = 1/sqrt(8), B_z = 1/sqrt(4 pi), rho = 1, P = 6, at rest, in the
    periodic box [-0.5, 1.5]^2: div B = db/dx != 0."""
    box = jspmhd.Box([-0.5, -0.5], [1.5, 1.5], periodic=True)
    x = jspmhd.lattice(box, n)
    q = np.sqrt(np.sum(x**2, -1)) * np.sqrt(8.0)
    B = np.zeros((len(x), 3))
    B[:, 0] = np.where(q < 1, q**8 - 2 * q**4 + 1, 0.0) / np.sqrt(4 * np.pi)
    B[:, 2] = 1 / np.sqrt(4 * np.pi)
    # cleaning only: no dissipation, no tensile or Borve term
    cfg = jspmhd.Config(box=box).ideal().replace(cleaning="hyperbolic")
    return jspmhd.make_particles(cfg, x, 4.0 / len(x), B=B, P=6.0)


def test_divergence_blob_is_cleaned():
    """div B error sum h |div B| / sum |B| falls >= 100x in ~3 crossing times (box 2 at
    c_h ~ 3.2) and the energy lost is what the parabolic term accounts for: E + E_psi
    changes by the time integral of sum m psi (dpsi/dt)_decay / rho (trapezoid rule), up to
    the integrator's O(dt^2) error (2.3% at C_cour = 0.3, 0.6% at 0.15 on this lattice)."""
    p, cfg = _divergence_blob(24)
    integ = Leapfrog()
    p, rates, d = integ.init(p, cfg)

    def figures(p, d):
        diag = jspmhd.diagnostics_from(p, cfg, d)
        Bmag = jnp.sqrt(jnp.sum((p.Brho * d.rho[:, None]) ** 2, axis=-1))
        err = jnp.sum(d.h * jnp.abs(d.gradients.div_B)) / jnp.sum(Bmag)
        return err, diag["total_energy"], diag["magnetic_energy"], cleaning_dissipation(
            p.m, d.rho, p.psi, d.dpsidt_decay)

    @jax.jit
    def advance(p, rates, dt):
        p, rates, d = integ.step(p, rates, dt, cfg)
        return p, rates, figures(p, d)

    err0, e0, emag0, decay = (float(f) for f in figures(p, d))
    t, t_end, lost = 0.0, 2.0, 0.0
    while t < t_end:
        dt = min(float(rates.dt), t_end - t)
        p, rates, f = advance(p, rates, dt)
        new_decay = float(f[3])
        lost += 0.5 * dt * (decay + new_decay)
        decay, t = new_decay, t + dt
    err, e, emag = (float(v) for v in f[:3])
    assert err0 > 1e-2 and err < err0 / 100
    assert lost < 0 and emag - emag0 < 0
    assert abs((e - e0) - lost) < 0.05 * abs(lost)
    # the magnetic energy lost is mostly the parabolic term's (the rest does work on the gas)
    assert abs(lost) > 0.8 * abs(emag - emag0)


def _wave():
    box = jspmhd.Box([0.0], [1.0], periodic=True)
    cfg = jspmhd.Config(box=box, cleaning="hyperbolic")
    n = 48
    x = jspmhd.lattice(box, n)
    s = np.sin(2 * np.pi * x[:, 0])
    B = np.stack([0.5 + 0.1 * s, 0.3 * s, 0.1 * np.ones(n)], -1)  # div B != 0 in 1D
    p, cfg = jspmhd.make_particles(cfg, x, 1.0 / n, v=[0.1, 0.0, 0.0], B=B, P=1.0)
    return p, cfg


def test_psi_in_snapshots_restart_and_old_files(tmp_path):
    p, cfg = _wave()
    path = tmp_path / "clean.h5"
    final, diag = run(p, cfg, 0.02, output_every=0.01, out=path, problem="wave", log=None,
                      steps_per_chunk=4)
    assert float(np.max(np.abs(final.psi))) > 0  # psi grew from div B
    assert diag["cleaning_energy"][0] == 0 and diag["cleaning_energy"][-1] > 0
    np.testing.assert_allclose(diag["total_energy"], diag["kinetic_energy"]
                               + diag["thermal_energy"] + diag["magnetic_energy"]
                               + diag["cleaning_energy"], rtol=1e-14)
    last = io.read(path).snapshots[-1]
    np.testing.assert_array_equal(last["psi"], np.asarray(final.psi))
    assert "dpsidt" in last["rates"]
    copy = tmp_path / "restart.h5"
    shutil.copyfile(path, copy)
    resumed, _ = resume(copy, index=1, log=None, steps_per_chunk=4)
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(final)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a file written before cleaning existed: no psi, no dpsidt -> zeros
    with h5py.File(copy, "a") as f:
        for g in f["snapshots"].values():
            del g["psi"], g["rates"]["dpsidt"]
    old = io.load_restart(copy)
    assert float(np.max(np.abs(old["particles"].psi))) == 0.0
    assert float(np.max(np.abs(old["rates"].dpsidt))) == 0.0
