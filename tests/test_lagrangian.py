"""Forces and energy rates from jax.grad of the constrained action vs the hand-coded ones."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_state

import jspmhd
import jspmhd.equations as jeq
from jspmhd import lagrangian
from jspmhd.density import DensityResult

TOL = 1e-11


def _fast_wave_1d(kernel="cubic", amplitude=0.2, n=64):
    """Large-amplitude 1D fast wave: density carried by the spacing, B and v perturbed."""
    kern = jspmhd.kernels.get_kernel(kernel)
    box = jspmhd.Box([0.0], [1.0], periodic=True)
    x0 = (np.arange(n) + 0.5) / n
    k = 2 * np.pi
    x = np.mod(x0 + amplitude * np.cos(k * x0) / k, 1.0)[:, None]
    s = np.sin(k * x[:, 0])
    v = np.stack([0.9 * amplitude * s, -0.4 * amplitude * s, -0.15 * amplitude * s], -1)
    B = np.stack([np.ones(n), np.sqrt(2) + 0.8 * amplitude * s, 0.5 + 0.3 * amplitude * s], -1)
    cfg = jspmhd.Config(box=box, kernel=kern, hfact=kern.default_hfact)
    return jspmhd.make_particles(cfg, x, 1.0 / n, v=v, B=B, P=0.6 * (1 + 0.45 * amplitude * s))


def _rates(p, cfg):
    """derivatives(), re-sizing the neighbour buffers if they overflow."""
    try:
        return jspmhd.derivatives(p, cfg), cfg
    except RuntimeError:
        cfg = jspmhd.ensure_neighbours(p, cfg.replace(neighbours=None))
        return jspmhd.derivatives(p, cfg), cfg


def _kdk(p, cfg, steps):
    """A few plain kick-drift-kick steps (test-local, so this file needs no integrator)."""
    d, cfg = _rates(p, cfg)
    for _ in range(steps):
        dt = 0.5 * float(d.dt)
        half = lambda q, r, dt=dt: q + 0.5 * dt * r  # noqa: E731
        kicked = (half(p.v, d.dvdt), half(p.Brho, d.dBrhodt), half(p.energy, d.denergydt))
        p = eqx.tree_at(lambda q: (q.v, q.Brho, q.energy), p, kicked)
        p = eqx.tree_at(lambda q: q.x, p, cfg.box.wrap(p.x + dt * p.v[:, : p.ndim]))
        d, cfg = _rates(p, cfg)
        p = eqx.tree_at(lambda q: (q.v, q.Brho, q.energy, q.h, q.rho), p,
                        (half(p.v, d.dvdt), half(p.Brho, d.dBrhodt), half(p.energy, d.denergydt),
                         d.h, d.rho))
    return p, jspmhd.ensure_neighbours(p, cfg.replace(neighbours=None))


def _orszag_tang_evolved(n=24, steps=5):
    # the paper's scheme (R on, no Borve term): the one the Lagrangian derives and conserves
    p, cfg = jspmhd.problems.orszag_tang(resolution=n, tensile_eps=0.8, borve_correction=False,
                                         resistivity_signal="fast")
    return _kdk(p, cfg, steps)


STATES = {
    "1D-fast-wave": lambda: _fast_wave_1d(),
    "2D-orszag-tang": lambda: _orszag_tang_evolved(),
    "3D-random": lambda: random_state(3, seed=30),
}


def _compare(p, cfg):
    ideal = cfg.ideal()
    hand = jspmhd.derivatives(p, ideal)
    auto = lagrangian.rates(p, ideal)
    scale = float(jnp.max(jnp.abs(auto["dvdt"])))
    force_err = float(jnp.max(jnp.abs(hand.dvdt - auto["dvdt"]))) / scale
    key = "dedt" if p.energy_variable == "total" else "dudt"
    escale = float(jnp.max(jnp.abs(auto[key])))
    energy_err = float(jnp.max(jnp.abs(hand.denergydt - auto[key]))) / escale
    return force_err, energy_err, hand, auto


@pytest.fixture(scope="module", params=list(STATES), ids=list(STATES))
def state(request):
    return STATES[request.param]()


def test_grad_of_action_equals_hand_coded(state):
    p, cfg = state
    force_err, energy_err, hand, auto = _compare(p, cfg)
    assert force_err < TOL
    assert energy_err < TOL
    # the thermal rate and the induction constraint come from the same action
    np.testing.assert_allclose(hand.dudt, auto["dudt"], rtol=0,
                               atol=TOL * float(jnp.max(jnp.abs(auto["dudt"]))))
    np.testing.assert_allclose(hand.drhodt, auto["drhodt"], rtol=0,
                               atol=TOL * float(jnp.max(jnp.abs(auto["drhodt"]))))
    # transverse forces exist (1D problems get them from the B/rho constraint)
    assert float(jnp.max(jnp.abs(auto["dvdt"][:, 1]))) > 1e-3 * float(
        jnp.max(jnp.abs(auto["dvdt"])))


@pytest.mark.parametrize("kernel", ["quintic", "wendland-c4"])
def test_other_kernels(kernel):
    p, cfg = _fast_wave_1d(kernel=kernel)
    force_err, energy_err, *_ = _compare(p, cfg)
    assert force_err < TOL and energy_err < TOL
    p, cfg = random_state(2, seed=31, kernel=kernel)
    force_err, energy_err, *_ = _compare(p, cfg)
    assert force_err < TOL and energy_err < TOL


def test_thermal_energy_variable():
    p, cfg = random_state(2, seed=32, energy_variable="thermal")
    force_err, energy_err, *_ = _compare(p, cfg)
    assert force_err < TOL and energy_err < TOL


def _fresh(p, cfg):
    return eqx.filter_jit(lambda q, c: jeq._derivatives(q, c))(p, cfg)


def test_comparison_fails_without_omega(monkeypatch, state):
    p, cfg = state
    original = jeq.density_on_rows  # the density solve of the hand-coded equations

    def no_grad_h(*args, **kwargs):
        r = original(*args, **kwargs)
        return DensityResult(h=r.h, rho=r.rho, omega=jnp.ones_like(r.omega), info=r.info)

    monkeypatch.setattr(jeq, "density_on_rows", no_grad_h)
    wrong = _fresh(p, cfg.ideal())
    auto = lagrangian.rates(p, cfg.ideal())
    err = float(jnp.max(jnp.abs(wrong.dvdt - auto["dvdt"])) / jnp.max(jnp.abs(auto["dvdt"])))
    assert err > 1e4 * TOL


def test_comparison_fails_without_anisotropic_term(monkeypatch, state):
    p, cfg = state
    original = jeq.stress_projections
    monkeypatch.setattr(jeq, "stress_projections",
                        lambda *a: (original(*a)[0], 0.0 * original(*a)[1]))
    wrong = _fresh(p, cfg.ideal())
    auto = lagrangian.rates(p, cfg.ideal())
    err = float(jnp.max(jnp.abs(wrong.dvdt - auto["dvdt"])) / jnp.max(jnp.abs(auto["dvdt"])))
    assert err > 1e6 * TOL


def test_noether_translation_and_rotation():
    p, cfg = random_state(3, seed=33, periodic=False)
    report = lagrangian.conservation_report(p, cfg)
    assert report["translation_invariance"] < 1e-13
    assert report["rotation_invariance"] < 1e-13
    # sum of the conservative forces vanishes: the action is translation invariant
    acc = lagrangian.accelerations(p, cfg.ideal())
    net = jnp.sum(p.m[:, None] * acc, 0)
    assert float(jnp.max(jnp.abs(net)) / jnp.sum(p.m[:, None] * jnp.abs(acc))) < 1e-13


def test_total_energy_rate_by_jvp(state):
    p, cfg = state
    report = lagrangian.conservation_report(p, cfg.replace(tensile_eps=0.0))
    assert abs(report["total_energy_rate"]) < 1e-12
    report = lagrangian.conservation_report(p, cfg)
    assert abs(report["total_energy_rate"] - report["tensile_work"]) < 1e-12
    assert report["min_heating"] >= 0.0
    assert report["momentum_rate"] < 1e-12


def test_jax_grad_through_constrained_energy_is_finite_at_coincident_particles():
    """Gradients are safe at r = 0 (two particles on top of each other)."""
    p, cfg = random_state(2, seed=34)
    # particle 1 moved onto particle 0, with h and rho solved for the new positions
    p, cfg = jspmhd.make_particles(cfg, p.x.at[1].set(p.x[0]), p.m, v=p.v, B=p.B,
                                   P=p.pressure, h=p.h)
    acc = lagrangian.accelerations(p, cfg.ideal())
    assert bool(jnp.all(jnp.isfinite(acc)))


def test_grad_wrt_parameters():
    """jax.grad of a scalar of the hand-coded rates w.r.t. config floats is finite."""
    p, cfg = random_state(1, seed=35)

    def loss(c):
        return jnp.sum(jeq._derivatives(p, c).dvdt ** 2)

    g = jax.grad(loss)(cfg)
    assert np.isfinite(float(g.tensile_eps)) and np.isfinite(float(g.tensile_n))
    eps = 1e-6
    fd = (loss(cfg.replace(tensile_eps=cfg.tensile_eps + eps))
          - loss(cfg.replace(tensile_eps=cfg.tensile_eps - eps))) / (2 * eps)
    np.testing.assert_allclose(float(g.tensile_eps), float(fd), rtol=1e-6)
