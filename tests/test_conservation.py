"""Round-off conservation of the hand-coded equations (float64), and that the checks bite."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import energy_residual, energy_terms, random_state

import jspmhd
import jspmhd.equations as jd

TOL = 1e-12


def _momentum_residual(p, d):
    m = p.m[:, None]
    return float(jnp.max(jnp.abs(jnp.sum(m * d.dvdt, 0))) / jnp.sum(m * jnp.abs(d.dvdt)))


@pytest.fixture(scope="module", params=[1, 2, 3], ids=lambda n: f"{n}D")
def state(request):
    return random_state(request.param, seed=10 + request.param)


def test_momentum_conserved_all_terms_on(state):
    p, cfg = state
    d = jspmhd.derivatives(p, cfg)
    assert float(jnp.max(jnp.abs(d.dvdt_tensile))) > 0  # the correction is active
    assert float(jnp.max(jnp.abs(d.dudt_dissipation))) > 0  # so is dissipation
    assert _momentum_residual(p, d) < TOL


def test_energy_conserved_with_dissipation(state):
    p, cfg = state
    d = jspmhd.derivatives(p, cfg.replace(tensile_eps=0.0))
    assert energy_residual(p, d) < TOL
    # total-energy variable: the returned de/dt equals the sum of its parts particle by particle
    parts = energy_terms(p, d)
    assert float(jnp.max(jnp.abs(p.m * d.denergydt - parts)) / jnp.max(jnp.abs(parts))) < TOL
    assert float(jnp.abs(jnp.sum(p.m * d.denergydt)) / jnp.sum(jnp.abs(parts))) < TOL


def test_energy_rate_equals_tensile_work(state):
    """Eq. (16): with R on, dE/dt = sum m v . (dv/dt)_R, and u is left alone."""
    p, cfg = state
    d = jspmhd.derivatives(p, cfg)
    work = jnp.sum(p.m * jnp.sum(p.v * d.dvdt_tensile, -1))
    assert abs(float(work)) / float(jnp.sum(jnp.abs(energy_terms(p, d)))) > 1e-3
    assert energy_residual(p, d, subtract_tensile_work=True) < TOL
    d0 = jspmhd.derivatives(p, cfg.replace(tensile_eps=0.0))
    np.testing.assert_allclose(d.dudt, d0.dudt, rtol=1e-13, atol=1e-13 * float(
        jnp.max(jnp.abs(d0.dudt))))


def test_conservative_tensile_variant_conserves_energy(state):
    p, cfg = state
    cfg = cfg.replace(tensile_energy="conservative")
    d = jspmhd.derivatives(p, cfg)
    assert energy_residual(p, d) < TOL
    assert _momentum_residual(p, d) < TOL


def test_borve_work_goes_where_borve_energy_says(state):
    """The Borve term's work, sum m v . (dv/dt)_Borve: with ``borve_energy="kinetic"`` it is
    the total energy's rate (u as without the term); with ``"conservative"`` the total energy
    is conserved to round-off and u pays the work particle by particle; the force is the
    same, and de/dt is the sum of its parts in both."""
    p, cfg = state
    cfg = cfg.replace(tensile_eps=0.0, borve_correction=True)
    off = jspmhd.derivatives(p, cfg.replace(borve_correction=False))
    kinetic = jspmhd.derivatives(p, cfg)
    conservative = jspmhd.derivatives(p, cfg.replace(borve_energy="conservative"))
    work = p.m * jnp.sum(p.v * (kinetic.dvdt - off.dvdt), -1)
    scale = float(jnp.sum(jnp.abs(energy_terms(p, off))))
    assert abs(float(jnp.sum(work))) / scale > 1e-4  # the term is active and does work
    assert abs(float(jnp.sum(energy_terms(p, kinetic)) - jnp.sum(work))) / scale < TOL
    atol = TOL * float(jnp.max(jnp.abs(off.dudt)))
    np.testing.assert_allclose(kinetic.dudt, off.dudt, rtol=TOL, atol=atol)
    np.testing.assert_allclose(conservative.dvdt, kinetic.dvdt, rtol=TOL,
                               atol=TOL * float(jnp.max(jnp.abs(kinetic.dvdt))))
    assert energy_residual(p, conservative) < TOL
    np.testing.assert_allclose(p.m * (off.dudt - conservative.dudt), work, rtol=1e-9,
                               atol=TOL * float(jnp.max(jnp.abs(work))))
    for d in (kinetic, conservative):
        parts = energy_terms(p, d)
        assert float(jnp.max(jnp.abs(p.m * d.denergydt - parts))
                     / jnp.max(jnp.abs(parts))) < TOL


def test_borve_energy_is_checked():
    with pytest.raises(ValueError, match=r"borve_energy: got 'heat'; allowed: \('kinetic'"):
        jspmhd.Config(box=jspmhd.Box([0.0], [1.0]), borve_energy="heat")


def test_thermal_energy_variable():
    p, cfg = random_state(2, seed=21, energy_variable="thermal")
    d = jspmhd.derivatives(p, cfg.replace(tensile_eps=0.0))
    np.testing.assert_array_equal(d.denergydt, d.dudt)
    assert energy_residual(p, d) < TOL
    assert _momentum_residual(p, d) < TOL


def test_dissipation_never_decreases_entropy(state):
    p, cfg = state
    ideal = jspmhd.derivatives(p, cfg.ideal())
    full = jspmhd.derivatives(p, cfg.replace(tensile_eps=0.0))
    # viscous and resistive heating are >= 0 particle by particle
    assert float(jnp.min(full.dudt_heating)) >= 0.0
    # the total entropy rate of dissipation (heating and conduction), sum m du/u, is >= 0
    du_diss = full.dudt - ideal.dudt
    np.testing.assert_allclose(du_diss, full.dudt_dissipation, rtol=1e-9,
                               atol=1e-9 * float(jnp.max(jnp.abs(du_diss))))
    assert float(jnp.sum(p.m * full.dudt_dissipation / full.u)) > 0.0


def test_uniform_state_has_zero_rates():
    for ndim, n1 in [(1, 32), (2, 16), (3, 8)]:
        box = jspmhd.Box([0.0] * ndim, [1.0] * ndim, periodic=True)
        x = jspmhd.lattice(box, n1)
        p, cfg = jspmhd.make_particles(jspmhd.Config(box=box), x, 1.0 / len(x),
                                       v=[0.3, -0.2, 0.1], B=[0.5, 0.2, -0.4], P=1.0)
        d = jspmhd.derivatives(p, cfg)
        scale = 1.0 / float(p.h[0])  # |grad W| ~ 1/h: rates are O(P/(rho h)) when nonzero
        assert float(jnp.max(jnp.abs(d.dvdt))) < 1e-12 * scale
        assert float(jnp.max(jnp.abs(d.dBrhodt))) < 1e-12 * scale
        assert float(jnp.max(jnp.abs(d.denergydt))) < 1e-12 * scale


def _perturbed_stress(factor):
    original = jd.stress_projections

    def perturbed(P, B, coef, gradW):
        iso, aniso = original(P, B, coef, gradW)
        if jnp.shape(P)[-1] != 1:  # the neighbour (b) side only: breaks the pair antisymmetry
            aniso = aniso * factor
        return iso, aniso

    return perturbed


def _fresh_derivatives(p, cfg):
    """Trace the right-hand side anew (so monkeypatched module globals take effect)."""
    return eqx.filter_jit(lambda q, c: jd._derivatives(q, c))(p, cfg)


def test_checks_catch_a_perturbed_term(monkeypatch):
    p, cfg = random_state(2, seed=12)
    cfg = cfg.replace(tensile_eps=0.0)
    good = _fresh_derivatives(p, cfg)
    assert _momentum_residual(p, good) < TOL and energy_residual(p, good) < TOL
    monkeypatch.setattr(jd, "stress_projections", _perturbed_stress(1.0 + 1e-6))
    bad = _fresh_derivatives(p, cfg)
    assert _momentum_residual(p, bad) > 100 * TOL
    assert energy_residual(p, bad) > 100 * TOL
