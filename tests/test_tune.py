"""Tuning through whole simulations (`jspmhd.tune`): gradients vs finite differences,
vmapped landscapes, the optax fit with bounds, the measures, and the tuning notebook.

One tiny problem (2D uniform-field clumping, 8 x 8 particles, 12 steps) is shared by the
default tests that run simulations; its gradient is compiled once (with
`tune.FAST_COMPILE`) and reused by the finite differences, the loop of the landscape test and
the fit. The Brio-Wu and linear-wave measures are checked on constructed states; gradients
through Brio-Wu and the agreement of `tune.evolve` with `jspmhd.simulation.simulate` are
``slow`` tests.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import cell_result, execute_notebook

import jspmhd
from jspmhd import tune

FAST = tune.FAST_COMPILE
SEED = {"tensile_eps": 0.8, "tensile_n": 5.0}


@pytest.fixture(scope="module")
def tiny():
    return tune.Objective(tune.uniform_field_problem(8, n_steps=12, velocity=1e-2))


@pytest.fixture(scope="module")
def brio_wu():
    return tune.brio_wu_problem(100.0, t_end=None, n_steps=12)


def _grad(obj, params):
    (total, (parts, infos)), grads = tune.value_and_grad(obj, params, compiler_options=FAST)
    return float(total), {k: float(v) for k, v in grads.items()}, infos


def test_gradient_matches_central_differences(tiny):
    total, grads, infos = _grad(tiny, SEED)
    assert math.isfinite(total)
    for info in infos.values():
        assert bool(info.valid) and float(info.dt_ratio) > 1.0
    fd = tune.finite_difference(tiny, SEED, step=1e-5, compiler_options=FAST)
    for name in SEED:
        assert grads[name] != 0.0
        assert abs(grads[name] - fd[name]) <= 1e-4 * abs(fd[name]), (name, grads[name], fd[name])


def test_finite_and_differentiable_at_eps_zero(tiny):
    params = {"tensile_eps": 0.0, "tensile_n": 5.0}
    total, grads, infos = _grad(tiny, params)
    assert math.isfinite(total) and all(math.isfinite(g) for g in grads.values())
    assert grads["tensile_n"] == 0.0  # R = eps f^n: no dependence on n at eps = 0
    fd = tune.finite_difference(tiny, params, step=1e-5, compiler_options=FAST)
    assert abs(grads["tensile_eps"] - fd["tensile_eps"]) <= 1e-4 * abs(fd["tensile_eps"])


def test_landscape_equals_loop(tiny):
    eps, ns = np.array([0.0, 0.4, 0.8]), np.array([2.0, 5.0])
    land = tune.loss_landscape(eps, ns, tiny, compiler_options=FAST)
    assert land["total"].shape == (3, 2)
    for i, e in enumerate(eps):
        for j, n in enumerate(ns):
            total, _, _ = _grad(tiny, {"tensile_eps": e, "tensile_n": n})
            np.testing.assert_allclose(land["total"][i, j], total, rtol=1e-9)
    assert land["uniform_field/clumping"].shape == (3, 2)
    assert np.all(land["uniform_field/converged"]) and not np.any(land["uniform_field/overflow"])


def test_fit_keeps_bounds_and_lowers_loss(tiny):
    seen = []
    res = tune.fit(tiny, SEED, steps=3, learning_rate=0.5, compiler_options=FAST,
                   callback=lambda i, p, loss, parts: seen.append(i))
    assert seen == [0, 1, 2, 3] and len(res.path) == 4
    assert res.path[0] == pytest.approx(SEED)
    for p in res.path:
        assert p["tensile_eps"] >= 0.0 and p["tensile_n"] >= 1.0
    assert res.best_loss < res.losses[0]


def test_reparametrisation_bounds():
    for bound, values in (((0.0, None), [0.0, 1e-3, 0.8, 7.0]), ((1.0, None), [1.0, 5.0]),
                          ((0.0, 2.0), [0.3, 1.9]), ((None, 3.0), [-1.0, 2.5])):
        for v in values:
            u = tune._to_free(v, bound)
            back, jac = tune._from_free(jnp.asarray(u), bound)
            assert float(back) == pytest.approx(v, abs=1e-9)
            assert float(jac) >= 0.0
        for u in (-60.0, 60.0):
            p = float(tune._from_free(jnp.asarray(u), bound)[0])
            assert (bound[0] is None or p >= bound[0]) and (bound[1] is None or p <= bound[1])


def test_apply_params_any_float_parameter():
    cfg = jspmhd.Config(box=jspmhd.Box([0.0], [1.0]))
    new = tune.apply_params(cfg, {"hfact": 1.3, "viscosity.alpha_min": 0.05, "gamma": 1.4,
                                  "tensile_eps": 0.0})
    assert float(new.hfact) == 1.3 and float(new.viscosity.alpha_min) == 0.05
    assert float(new.eos.gamma) == 1.4 and float(new.tensile_eps) == 0.0
    with pytest.raises(ValueError, match="unknown float parameter"):
        tune.apply_params(cfg, {"kernel": 1.0})


def test_brio_wu_measure_matches_validation():
    from jspmhd.exact import mhd_riemann
    from jspmhd.problems.brio_wu import BRIO_WU_LEFT, BRIO_WU_RIGHT
    from jspmhd.validation import l1_error_1d

    prob = tune.brio_wu_problem(100.0, t_end=0.05, dt=0.05)
    p = prob.particles  # measured against the exact solution at t_end
    total, parts = prob.measure(p, prob.config)
    ref = l1_error_1d(p, lambda x: mhd_riemann(BRIO_WU_LEFT, BRIO_WU_RIGHT, 2.0, x, prob.t_end),
                      x_range=(-0.45, 0.45))
    for f in prob.fields:
        assert float(parts[f"L1_{f}"]) == pytest.approx(ref[f], rel=1e-6, abs=1e-9)
    assert float(total) == pytest.approx(np.mean(list(ref.values())), rel=1e-6)


def test_linear_wave_measure_phase_and_amplitude():
    prob = tune.linear_wave_problem(resolution=16, noise=0.0, periods=1e-3, dt=1e-3)
    p, cfg = prob.particles, prob.config
    at_start = dataclasses.replace(prob, phase_exact=0.0)
    loss, parts = at_start.measure(p, cfg)
    assert abs(float(parts["amplitude_error"])) < 0.02
    assert abs(float(parts["phase_error"])) < 1e-3
    # the initial wave, measured as if it should have travelled 0.3 rad: it lags by 0.3
    lagging = dataclasses.replace(prob, phase_exact=0.3)
    _, parts = lagging.measure(p, cfg)
    assert float(parts["phase_error"]) == pytest.approx(0.3, abs=1e-3)
    # twice the perturbation: amplitude error +1
    doubled = dataclasses.replace(at_start, amplitude=0.5 * prob.amplitude)
    _, parts = doubled.measure(p, cfg)
    assert float(parts["amplitude_error"]) == pytest.approx(1.0, abs=0.05)


def test_clumping_measure(tiny):
    prob = tiny.problems["uniform_field"]
    p, cfg = prob.particles, prob.config
    assert float(tune.clumping(p, cfg, prob.reference)) < 1e-3
    assert float(tune.min_separation(p, cfg)) == pytest.approx(1 / float(cfg.hfact), rel=1e-2)
    # pair up the columns: x of every odd column moved halfway towards its left neighbour
    x = np.asarray(p.x).copy()
    dx = 1.0 / 8
    col = np.round((x[:, 0] - 0.5 * dx) / dx).astype(int)
    x[col % 2 == 1, 0] -= 0.5 * dx
    paired = dataclasses.replace(p, x=jnp.asarray(x))
    assert float(tune.min_separation(paired, cfg)) < 0.5
    assert float(tune.clumping(paired, cfg, prob.reference)) > 0.2


@pytest.mark.slow
def test_brio_wu_gradient_matches_central_differences(brio_wu):
    total, grads, infos = _grad(brio_wu, SEED)
    assert bool(infos["brio_wu"].valid)
    fd = tune.finite_difference(brio_wu, SEED, step=1e-5, compiler_options=FAST)
    for name in SEED:
        assert abs(grads[name] - fd[name]) <= 1e-4 * abs(fd[name]), (name, grads[name], fd[name])


@pytest.mark.slow
def test_evolve_matches_simulate(brio_wu):
    from jspmhd.simulation import simulate

    final, info = tune.final_state(brio_wu, SEED)
    config = tune.apply_params(brio_wu.config, SEED)
    ref = simulate(brio_wu.particles, config, brio_wu.t_end, n_steps=brio_wu.n_steps)
    assert not bool(ref.overflow) and not bool(info.overflow)
    for field in ("x", "v", "Brho", "energy", "rho", "h"):
        np.testing.assert_allclose(getattr(final, field), getattr(ref.particles, field),
                                   rtol=1e-10, atol=1e-12)


def test_tuning_notebook_runs():
    """The notebook executes top to bottom at reduced size (JSPMHD_NOTEBOOK_SMALL=1, ~2 min)."""
    pytest.importorskip("optax")
    pytest.importorskip("matplotlib")
    result = cell_result(execute_notebook("tune_tensile"))
    assert result["landscape_finite"]
    assert result["tuned_loss"] < result["seed_loss"]
    assert result["tuned_eps"] >= 0.0 and result["tuned_n"] >= 1.0
    assert result["min_sep_off"] < result["min_sep_seed"]  # eps = 0 pairs up
