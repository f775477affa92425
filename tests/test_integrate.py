"""Integrators, `simulate` and the diffrax adapter on small smooth problems."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jspmhd
from jspmhd import _diffrax
from jspmhd.integrate import Leapfrog, PredictorCorrector
from jspmhd.simulation import simulate

T_WAVE = 0.1


def sound_wave(n=64, amplitude=1e-4):
    """1D periodic sound wave (standing: v = A c sin 2 pi x), dissipation off, c = 1."""
    box = jspmhd.Box([0.0], [1.0], periodic=True)
    cfg = jspmhd.Config(box=box).ideal().replace(density_tolerance=1e-12)
    x = jspmhd.lattice(box, n)
    v = np.zeros((n, 3))
    v[:, 0] = amplitude * np.sin(2 * np.pi * x[:, 0])
    return jspmhd.make_particles(cfg, x, 1.0 / n, v=v, P=0.6)


def mhd_wave(n=32):
    """1D periodic MHD state with Bx, By and a velocity perturbation (tensile term active)."""
    box = jspmhd.Box([0.0], [1.0], periodic=True)
    cfg = jspmhd.Config(box=box).replace(density_tolerance=1e-12)
    x = jspmhd.lattice(box, n)
    s = np.sin(2 * np.pi * x[:, 0])
    v = np.stack([0.1 * s, 0.1 * np.cos(2 * np.pi * x[:, 0]), np.zeros(n)], -1)
    B = np.stack([np.ones(n), 0.5 * s, np.zeros(n)], -1)
    return jspmhd.make_particles(cfg, x, 1.0 / n, v=v, B=B, P=0.6)


@eqx.filter_jit
def _steps(integrator, particles, config, dt, n):
    particles, rates, _ = integrator.init(particles, config)

    def body(i, state):
        p, r = state
        p, r, _ = integrator.step(p, r, dt, config)
        return p, r

    return jax.lax.fori_loop(0, n, body, (particles, rates))[0]


def _run(integrator, particles, config, n):
    return _steps(integrator, particles, config, jnp.asarray(T_WAVE / n), jnp.asarray(n))


def test_uniform_state_stays_uniform():
    box = jspmhd.Box([0.0], [1.0], periodic=True)
    cfg = jspmhd.Config(box=box).ideal().replace(density_tolerance=1e-12)
    x = jspmhd.lattice(box, 64)
    v0, B0 = np.array([0.3, -0.2, 0.1]), np.array([0.5, 0.3, 0.2])
    p, cfg = jspmhd.make_particles(cfg, x, 1.0 / len(x), v=v0, B=B0, P=0.6)
    res = simulate(p, cfg, 0.05, output_times=[0.025, 0.05], max_steps_per_output=40)
    assert bool(res.complete) and not bool(res.overflow)
    assert int(res.steps) > 4
    np.testing.assert_allclose(np.asarray(res.times), [0.025, 0.05])
    assert float(res.t) == 0.05
    f = res.particles
    np.testing.assert_allclose(np.asarray(f.v), np.broadcast_to(v0, f.v.shape), rtol=0,
                               atol=1e-13)
    np.testing.assert_allclose(np.asarray(f.B), np.broadcast_to(B0, f.B.shape), rtol=0,
                               atol=1e-13)
    # drifted by v t and wrapped into the box
    shift = np.asarray(box.displacement(f.x, jnp.asarray(x) + 0.05 * v0[:1]))
    assert np.max(np.abs(shift)) < 1e-13
    assert float(jnp.min(f.x)) >= 0.0 and float(jnp.max(f.x)) < 1.0
    assert np.ptp(np.asarray(f.rho)) < 1e-12
    # snapshots are the states at the output times; diagnostics rows are time ordered
    assert res.snapshots.x.shape == (2, len(x), 1)
    np.testing.assert_array_equal(np.asarray(res.snapshots.x[-1]), np.asarray(f.x))
    d = {k: np.asarray(v) for k, v in res.diagnostics.items()}
    assert d["time"].shape == (1 + 2 * 40,)
    valid = d["valid"]
    t = d["time"][valid]
    assert valid.sum() == int(res.steps) + 1
    assert t[0] == 0.0 and t[-1] == 0.05 and 0.025 in t and np.all(np.diff(t) > 0)
    assert np.all(d["dt"][valid][1:] <= d["dt_max"][valid][1:] * (1 + 1e-12))


@pytest.mark.parametrize("integrator", [Leapfrog(), PredictorCorrector()],
                         ids=["leapfrog", "predictor-corrector"])
def test_second_order_convergence(integrator):
    p, cfg = sound_wave()
    ref = _run(integrator, p, cfg, 512)
    errors = [float(jnp.max(jnp.abs(_run(integrator, p, cfg, n).v - ref.v)))
              for n in (16, 32, 64)]
    ratios = [errors[i] / errors[i + 1] for i in range(len(errors) - 1)]
    assert errors[-1] < 1e-8
    assert min(ratios) >= 3.5, (errors, ratios)


def test_simulate_n_steps_matches_manual_steps():
    p, cfg = sound_wave()
    manual = _run(Leapfrog(), p, cfg, 16)
    res = simulate(p, cfg, T_WAVE, n_steps=16)
    assert int(res.steps) == 16 and float(res.t) == T_WAVE
    for name in ("x", "v", "energy", "rho", "h"):
        np.testing.assert_allclose(np.asarray(getattr(res.particles, name)),
                                   np.asarray(getattr(manual, name)), rtol=1e-12, atol=1e-14)
    d = res.diagnostics
    assert d["time"].shape == (17,) and bool(jnp.all(d["valid"]))
    np.testing.assert_allclose(np.asarray(d["dt"][1:]), T_WAVE / 16)
    e = np.asarray(d["total_energy"])
    assert abs(e[-1] - e[0]) < 1e-12 * abs(e[0])


def test_grad_wrt_tensile_eps_matches_finite_difference():
    p, cfg = mhd_wave()

    def loss(eps):
        res = simulate(p, cfg.replace(tensile_eps=eps), 0.04, n_steps=4)
        f = res.particles
        return jnp.sum(f.m * jnp.sum(f.v**2, axis=-1)) + jnp.sum(f.Brho[:, 1] ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    eps, delta = 0.8, 1e-3
    value, grad = value_and_grad(jnp.asarray(eps))
    assert np.isfinite(float(value)) and np.isfinite(float(grad)) and float(grad) != 0.0
    up, _ = value_and_grad(jnp.asarray(eps + delta))
    down, _ = value_and_grad(jnp.asarray(eps - delta))
    fd = (float(up) - float(down)) / (2 * delta)
    assert abs(fd - float(grad)) <= 1e-5 * abs(float(grad)), (fd, float(grad))


def test_diffrax_agrees_with_leapfrog_at_second_order():
    p, cfg = sound_wave()

    @jax.jit
    def heun(dt):
        final, _ = _diffrax.solve(p, cfg, T_WAVE, dt0=dt, max_steps=128)
        return final

    ref = _run(Leapfrog(), p, cfg, 512)
    diffs, errors = [], []
    for n in (16, 32, 64):
        native = _run(Leapfrog(), p, cfg, n)
        other = heun(jnp.asarray(T_WAVE / n))
        diffs.append(float(jnp.max(jnp.abs(native.v - other.v))))
        errors.append(float(jnp.max(jnp.abs(other.v - ref.v))))
    # the diffrax run converges to the same solution, at second order
    assert errors[-1] < 1e-8
    assert all(errors[i] / errors[i + 1] >= 3.5 for i in range(2)), errors
    assert all(diffs[i] / diffs[i + 1] >= 3.0 for i in range(2)), diffs
    # and its final state has a consistent cache and wrapped positions
    final = heun(jnp.asarray(T_WAVE / 16))
    assert float(jnp.min(final.x)) >= 0.0 and float(jnp.max(final.x)) < 1.0


@pytest.mark.parametrize("integrator", [Leapfrog(), PredictorCorrector()],
                         ids=["leapfrog", "predictor-corrector"])
def test_first_slot_of_a_pending_loop_is_init(integrator):
    """The loops evaluate the initial rates in their first slot (one right-hand side in the
    compiled program): that slot is a step of dt = 0 that leaves x, v, B/rho and the energy
    bit for bit (on a periodic box whose lower corner is not 0: the drift's wrap keeps in-box
    positions exactly), so it evaluates at the state itself and returns `init`'s h, rho,
    rates and diagnostics row (to round-off: the slot and `init` are different compiled
    programs, which XLA may fuse and round differently; an evaluation elsewhere or a missing
    one differs at O(1)), and it leaves t and the step counter alone."""
    from jspmhd.simulation import _initial_carry, _pending_carry, _take_step

    box = jspmhd.Box([-0.5, -0.25], [0.5, 0.75], periodic=True)
    rng = np.random.default_rng(3)
    x = np.asarray(box.lower) + np.mod(jspmhd.lattice(box, 10) - np.asarray(box.lower)
                                       + rng.normal(scale=0.01, size=(100, 2)), 1.0)
    cfg = jspmhd.Config(box=box)
    # a non-uniform pressure: at P_a = P_b the conductivity's signal speed sqrt(|P_a -
    # P_b| / rho) turns the last bit of P into 1e-8 (sqrt of an ulp)
    p, cfg = jspmhd.make_particles(cfg, x, 0.01, v=rng.normal(size=(100, 3)),
                                   B=rng.normal(size=(100, 3)), P=1.0 + 0.5 * rng.random(100))
    cfg = jspmhd.ensure_neighbours(p, cfg).replace(checks="off")
    t0, s0 = jnp.asarray(0.25), jnp.asarray(7, jnp.int32)
    ref = eqx.filter_jit(_initial_carry)(integrator, p, cfg, t0, s0)
    pending = _pending_carry(integrator, p, cfg, t0, s0)
    got = eqx.filter_jit(lambda c: _take_step(integrator, cfg, c, 0.01, c.t + 0.01))(pending)
    assert bool(pending.pending) and not bool(got.pending)
    assert float(got.t) == 0.25 and int(got.step) == 7
    for name in ("x", "v", "Brho", "energy"):  # the state itself: a step of dt = 0
        a, b, c = (np.asarray(getattr(q, name)) for q in (got.particles, ref.particles, p))
        assert np.array_equal(a, b) and np.array_equal(a, c), name
    for a, b in zip(jax.tree.leaves(([getattr(got.particles, n) for n in ("h", "rho",
                                                                            "pressure")],
                                     got.rates, got.row)),
                    jax.tree.leaves(([getattr(ref.particles, n) for n in ("h", "rho",
                                                                            "pressure")],
                                     ref.rates, ref.row))):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and a.dtype == b.dtype
        if np.issubdtype(b.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * max(np.max(np.abs(b)), 1e-300))
        else:
            assert np.array_equal(a, b)
    # a wrap of in-box positions is the identity (mod would move them by an ulp here)
    assert np.array_equal(np.asarray(box.wrap(p.x)), np.asarray(p.x))


def test_a_run_traces_its_evaluation_once(monkeypatch):
    """`run` traces the loop state's shapes (the initial evaluation) and then the chunk's
    loop, whose evaluation reuses the first trace (`integrate.evaluate` is an inlined jit):
    one trace of the right-hand side per run, also where a switch reads the previous step's
    acceleration (Cullen & Dehnen, the blast wave's default: the initial evaluation passed
    None for it and the steps an array, so the right-hand side was traced twice, ~0.2 s of
    a first blast run). The size is used by no other test (no in-memory cache hit)."""
    from jspmhd import equations
    from jspmhd.problems import blast_wave

    traced = []
    original = equations._evaluate

    def counting(*args, **kwargs):
        traced.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(equations, "_evaluate", counting)
    particles, config = blast_wave(resolution=22)
    assert isinstance(config.viscosity, jspmhd.switches.CullenDehnen)
    jspmhd.run(particles, config, 2e-4, progress=False, log=None)
    assert len(traced) == 1
