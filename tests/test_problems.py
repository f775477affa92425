"""Initial conditions of the test problems: counts, densities, masses, boundaries, registry."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

import jspmhd
from jspmhd.exact import linear_wave_eigenvector
from jspmhd.problems import (
    PROBLEMS,
    blast_wave,
    brio_wu,
    field_loop,
    get_problem,
    linear_wave,
    linear_wave_period,
    rotor,
    shock_tube,
)
from jspmhd.problems.shock_tube import lattice_density_factor, parse_state
from jspmhd.simulation import simulate

# small sizes shared by several tests (one compilation per particle count)
BW_RES = 200.0


@pytest.fixture(scope="module")
def bw():
    return brio_wu(BW_RES)


def test_registry_lists_every_problem():
    names = {"shock-tube", "brio-wu", "blast-wave", "linear-wave", "rotor", "field-loop",
             "orszag-tang"}
    assert names <= set(PROBLEMS)
    assert get_problem("brio_wu").t_end == 0.1
    assert get_problem("blast-wave").t_end == 0.02
    assert get_problem("rotor").t_end == 0.15
    assert get_problem("field-loop").t_end == 2.0
    assert get_problem("linear-wave").t_end == 0.5
    assert get_problem("brio-wu").ndim == 1 and get_problem("rotor").ndim == 2
    params = get_problem("brio-wu").parameters
    assert math.isclose(params["resolution"], 1 / 0.0007)
    assert get_problem("blast-wave-3d").parameters["resolution"] == 48
    for spec in PROBLEMS.values():
        assert spec.description


def test_brio_wu_particles(bw):
    p, c = bw
    x = np.asarray(p.x[:, 0])
    fixed = np.asarray(p.fixed)
    free = ~fixed
    dx_left = 1.0 / BW_RES
    # equal masses; 100 free particles on the left, 8x coarser on the right
    assert np.ptp(np.asarray(p.m)) == 0.0
    assert np.sum(free & (x < 0)) == 100
    # cell-centred from the jump: i = 0, 1, ... at (i + 1/2) dx, up to x = 0.5 included
    assert np.sum(free & (x > 0)) == math.floor(0.5 / (8 * dx_left) + 0.5)
    assert np.all(np.diff(x) > 0)
    # fixed layers beyond both ends, deeper than the kernel support of their neighbours
    h = np.asarray(p.h)
    assert np.all((x[fixed] < -0.5) | (x[fixed] > 0.5))
    left, right = fixed & (x < 0), fixed & (x > 0)
    assert x[free].min() - x[left].min() >= 2 * c.kernel.support * h[left].max() * 0.9
    assert x[right].max() - x[free].max() >= 2 * c.kernel.support * h[right].max() * 0.9
    assert not any(c.box.periodic)
    assert float(c.box.lower[0]) < x.min() and float(c.box.upper[0]) > x.max()
    # solved density equals the states away from the jump and the outer edges
    rho = np.asarray(p.rho)
    sel_l = free & (x < -0.03)
    sel_r = free & (x > 0.1)
    np.testing.assert_allclose(rho[sel_l], 1.0, rtol=1e-6)
    np.testing.assert_allclose(rho[sel_r], 0.125, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(p.pressure)[sel_l], 1.0, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(p.pressure)[sel_r], 0.1, rtol=1e-10)
    B = np.asarray(p.B)
    np.testing.assert_allclose(B[:, 0], 0.75, rtol=1e-12)
    np.testing.assert_allclose(B[sel_l, 1], 1.0, rtol=1e-12)
    np.testing.assert_allclose(B[sel_r, 1], -1.0, rtol=1e-12)
    assert float(c.gamma) == 2.0
    assert float(c.tensile_eps) == 0.0
    np.testing.assert_allclose(np.asarray(p.alpha_u), float(c.conductivity.alpha_min))


def test_brio_wu_default_size():
    """The paper's spacing 0.0007 gives 714 + 89 free particles (positions only, no solve)."""
    assert math.floor(0.5 / 0.0007 + 0.5) == 714
    assert math.floor(0.5 / (8 * 0.0007) + 0.5) == 89


def test_shock_tube_smoothing_and_states():
    left = {"rho": 1.0, "P": 1.0, "By": 0.5}
    right = (0.25, 0.1, 0.0, 0.0, 0.0, 0.0, -0.5)
    p, c = shock_tube(left, right, gamma=1.4, resolution=100, smoothing=2.0, boundary_width=4)
    x = np.asarray(p.x[:, 0])
    rho = np.asarray(p.rho)
    free = ~np.asarray(p.fixed)
    # spacing follows the smoothed density: monotone density through the jump
    core = free & (np.abs(x) < 0.2)
    assert np.all(np.diff(rho[core]) <= 1e-9)
    np.testing.assert_allclose(rho[free & (x < -0.1)], 1.0, rtol=2e-4)
    np.testing.assert_allclose(rho[free & (x > 0.15)], 0.25, rtol=2e-4)
    dx = np.diff(x)
    np.testing.assert_allclose(dx[x[1:] < -0.1], 0.01, rtol=1e-4)
    np.testing.assert_allclose(dx[x[:-1] > 0.15], 0.04, rtol=1e-4)
    assert float(c.gamma) == 1.4


def test_shock_tube_rejects_bad_states():
    with pytest.raises(ValueError, match="Bx"):
        shock_tube((1, 1, 0, 0, 0, 1.0), (1, 1, 0, 0, 0, 0.5), resolution=50)
    with pytest.raises(ValueError, match="rho and P"):
        parse_state((0.0, 1.0))
    with pytest.raises(ValueError, match="unknown keys"):
        parse_state({"rho": 1, "P": 1, "pressure": 2})


def test_lattice_density_factor():
    from jspmhd.kernels import CubicSpline

    k = CubicSpline()
    assert abs(lattice_density_factor(k, 1.2) - 1.0017642) < 1e-6
    assert abs(lattice_density_factor(k, 1.2, (1.0, 1.0)) - 1.0) < 1e-3


@pytest.mark.parametrize("kind", ["fast", "slow", "alfven"])
def test_linear_wave_1d(kind):
    A = 1e-4
    res = 32
    p, c = linear_wave(kind, resolution=res, amplitude=A)
    assert p.n == res
    _, R = linear_wave_eigenvector(kind, 1.0, 0.6, (1.0, math.sqrt(2.0), 0.5), 5.0 / 3.0)
    x = np.asarray(p.x[:, 0])
    phase = np.sin(2 * np.pi * x)
    # the density perturbation is carried by the spacing (equal masses)
    assert np.ptp(np.asarray(p.m)) == 0.0
    drho = np.asarray(p.rho) - 1.0
    assert np.max(np.abs(drho - A * R["rho"] * phase)) < 0.03 * A
    v = np.asarray(p.v)
    B = np.asarray(p.B)
    np.testing.assert_allclose(v[:, 1], A * R["vy"] * phase, atol=1e-3 * A)
    np.testing.assert_allclose(B[:, 0], 1.0, rtol=1e-12)
    np.testing.assert_allclose(B[:, 2], 0.5 + A * R["Bz"] * phase, atol=0.03 * A)
    assert c.box.periodic == (True,)
    assert math.isclose(linear_wave_period(kind), {"fast": 0.5, "slow": 2.0, "alfven": 1.0}[kind])


def test_linear_wave_2d_oblique():
    A = 1e-4
    p, c = linear_wave("fast", ndim=2, resolution=16, amplitude=A)
    theta = math.atan2(1.0, 2.0)
    khat = np.array([math.cos(theta), math.sin(theta)])
    np.testing.assert_allclose(np.asarray(c.box.size), [1 / khat[0], 1 / khat[1]])
    _, R = linear_wave_eigenvector("fast", 1.0, 0.6, (1.0, math.sqrt(2.0), 0.5), 5.0 / 3.0)
    s = np.asarray(p.x) @ khat
    drho = np.asarray(p.rho) - 1.0
    assert np.max(np.abs(drho - A * R["rho"] * np.sin(2 * np.pi * s))) < 0.1 * A
    # the parallel field is uniform, the field is divergence-free in the wave frame
    B = np.asarray(p.B)
    np.testing.assert_allclose(B[:, :2] @ khat, 1.0, rtol=1e-12)


def test_blast_wave():
    p, c = blast_wave(20)
    assert p.n == 400
    P = np.asarray(p.pressure)
    r = np.linalg.norm(np.asarray(p.x), axis=-1)
    assert np.all(P[r < 0.05] == pytest.approx(1000.0))
    assert np.all(P[r >= 0.05] == pytest.approx(1.0))
    assert np.sum(r < 0.05) == 4
    np.testing.assert_allclose(np.asarray(p.rho), 1.0, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(p.B)[:, 0], 10 / np.sqrt(4 * np.pi))
    assert float(c.gamma) == 1.4 and all(c.box.periodic)


def test_rotor():
    p, c = rotor(40 * np.sqrt(10.0))
    x = np.asarray(p.x)
    r = np.linalg.norm(x, axis=-1)
    rho = np.asarray(p.rho)
    assert np.ptp(np.asarray(p.m)) == 0.0
    # the disc is 10x denser (finer lattice), the ambient medium at rho = 1
    assert np.median(rho[r < 0.05]) == pytest.approx(10.0, rel=2e-3)
    assert np.median(rho[r > 0.2]) == pytest.approx(1.0, rel=2e-3)
    n_disc = np.sum(r < 0.1)
    assert n_disc == pytest.approx(10 * np.pi * 0.1**2 * 40**2, rel=0.05)
    v = np.asarray(p.v)
    inner = r < 0.1
    np.testing.assert_allclose(np.linalg.norm(v[inner, :2], axis=-1), 20 * r[inner], rtol=1e-12)
    assert np.all(v[r > 0.115] == 0.0)
    assert float(c.gamma) == 1.4


def test_field_loop():
    p, c = field_loop(16)
    assert p.n == 32 * 16
    B = np.asarray(p.B)
    r = np.linalg.norm(np.asarray(p.x), axis=-1)
    Bmag = np.linalg.norm(B, axis=-1)
    np.testing.assert_allclose(Bmag[(r < 0.3) & (r > 0)], 1e-3, rtol=1e-12)
    assert np.all(Bmag[r >= 0.3] == 0.0)
    np.testing.assert_allclose(np.asarray(p.v)[:, :2], np.broadcast_to([2.0, 1.0], (p.n, 2)))
    np.testing.assert_allclose(np.asarray(p.rho), 1.0, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(c.box.size), [2.0, 1.0])


def test_orszag_tang_registered_setup_still_works():
    p, c = get_problem("orszag-tang").setup(16)
    assert p.n == 256 and isinstance(c, jspmhd.Config)


def test_shock_tube_inflow_keeps_a_uniform_stream_uniform():
    """A uniform state streaming at vx = 1 through the tube: the fixed inflow layer drifts in
    (Config.drift_fixed), so no gap opens and the density of the free particles stays 1."""
    state = (1.0, 1.0, 1.0, 0.0, 0.0, 0.5, 0.3, 0.0)
    p, cfg = shock_tube(state, state, gamma=5 / 3, resolution=100, inflow_time=0.2)
    assert cfg.drift_fixed and cfg.borve_correction
    res = simulate(p, cfg, 0.2)
    assert bool(res.complete) and not bool(res.overflow)
    q = res.particles
    inside = np.abs(np.asarray(q.x[:, 0])) < 0.45
    assert np.sum(inside) > 80
    np.testing.assert_allclose(np.asarray(q.rho)[inside], 1.0, atol=2e-3)
    np.testing.assert_allclose(np.asarray(q.v)[inside, 0], 1.0, atol=2e-3)
    # without drifting the fixed particles the inflow end starves (h runs away there and
    # the neighbour list overflows: checks="off" returns that state instead of re-running;
    # with a 21% skin, so that h can run away far enough before the list overflows)
    wide = cfg.neighbours.replace(skin=0.21)
    still = simulate(p, cfg.replace(drift_fixed=False, checks="off", neighbours=wide),
                     0.2).particles
    assert float(np.min(np.asarray(still.rho)[inside])) < 0.9


def test_blast_wave_defaults_follow_ndim(monkeypatch):
    """``blast-wave`` is 100^2 with r < 0.05 in 2D, and with ``ndim=3`` the 3D problem's
    48^3 with r < 0.1 (``--set ndim=3`` alone is not 10^6 particles)."""
    import importlib

    module = importlib.import_module("jspmhd.problems.blast_wave")  # (the module, which
    # jspmhd.problems.blast_wave, the function, shadows as an attribute)

    def lattice_only(config, x, m, B, P, headroom):
        return dict(n=len(x), hot=int(np.sum(P > 10.0)), ndim=x.shape[1],
                    headroom=headroom), None

    monkeypatch.setattr(module, "make_particles", lattice_only)
    flat = module.blast_wave()[0]
    assert flat["ndim"] == 2 and flat["n"] == 100**2
    assert flat["headroom"] == module.HEADROOM_2D
    assert abs(flat["hot"] - np.pi * 0.05**2 * 100**2) < 10
    cube = module.blast_wave(ndim=3)[0]
    assert cube == module.blast_wave_3d()[0]
    assert cube["ndim"] == 3 and cube["n"] == 48**3 and cube["headroom"] == jspmhd.Headroom()
    assert abs(cube["hot"] - 4 / 3 * np.pi * 0.1**3 * 48**3) < 30
    with pytest.raises(ValueError, match="resolution: must be a positive integer"):
        module.blast_wave(50.5)


def test_blast_wave_3d_sets_up_and_conserves():
    """The registered 3D problem: a hot sphere in a periodic cube; its conservative equations
    (config.ideal()) keep momentum and energy to round-off, so does its whole config (the
    Borve work from u), and it steps."""
    from conftest import energy_residual

    p, c = get_problem("blast-wave-3d").setup(resolution=10)
    assert p.n == 1000 and p.x.shape == (1000, 3) and c.box.periodic == (True,) * 3
    hot = np.asarray(p.pressure) > 10.0
    assert 0 < hot.sum() < 20
    # a random velocity field, so that every term of de/dt is exercised (v = 0 at t = 0)
    import equinox as eqx

    v = 0.1 * np.random.default_rng(0).standard_normal((p.n, 3))
    q = eqx.tree_at(lambda s: s.v, p, jnp.asarray(v))
    d = jspmhd.derivatives(q, c.ideal())
    m = np.asarray(p.m)[:, None]
    dvdt = np.asarray(d.dvdt)
    assert np.max(np.abs(np.sum(m * dvdt, 0))) < 1e-12 * np.sum(m * np.abs(dvdt))
    assert energy_residual(q, d) < 1e-12
    # with every term of the problem's own config (dissipation, the Borve term): in 3D the
    # Borve term's work comes from u, so the total energy is conserved to round-off too; a
    # field with div B != 0 (perturbed B/rho) makes that work non-zero, and with its work in
    # e (the 2D problem's choice) the rate is off
    assert c.borve_correction and c.borve_energy == "conservative"
    assert get_problem("blast-wave").setup(resolution=20)[1].borve_energy == "kinetic"
    B = np.asarray(p.Brho * p.rho[:, None])
    B = B * (1.0 + 0.2 * np.random.default_rng(1).standard_normal((p.n, 3)))
    q, cq = jspmhd.make_particles(c, p.x, p.m, v=v, B=B, P=p.pressure, h=p.h)
    assert energy_residual(q, jspmhd.derivatives(q, cq)) < 1e-12
    assert energy_residual(q, jspmhd.derivatives(q, cq.replace(borve_energy="kinetic"))) > 1e-9
    res = simulate(p, c, 2e-4)
    assert bool(res.complete) and not bool(res.overflow) and int(res.steps) > 0


def test_ryu_jones_2a_registered_with_its_exact_solution():
    from jspmhd.exact import mhd_riemann_structure
    from jspmhd.problems.ryu_jones import RYU_JONES_2A_LEFT, RYU_JONES_2A_RIGHT

    spec = get_problem("ryu-jones-2a")
    assert spec.ndim == 1 and spec.t_end == 0.2
    assert math.isclose(spec.parameters["resolution"], 1 / 0.0007)
    p, cfg = spec.setup(200.0)
    rp = spec.riemann_problem(cfg)
    assert rp["left"] == list(RYU_JONES_2A_LEFT) and rp["right"] == list(RYU_JONES_2A_RIGHT)
    assert rp["gamma"] == pytest.approx(5 / 3) and cfg.drift_fixed
    kinds = [w["kind"] for w in mhd_riemann_structure(rp["left"], rp["right"],
                                                      rp["gamma"])["waves"]]
    assert kinds.count("rotational") == 2 and len(kinds) == 7
    x = np.asarray(p.x[:, 0])
    left = x < 0
    np.testing.assert_allclose(np.asarray(p.v)[left, 2], 0.5)
    np.testing.assert_allclose(np.asarray(p.B)[~left, 1], 4 / np.sqrt(4 * np.pi))


def test_shock_tube_resistivity_default_and_brio_wu_setting(bw):
    _, cfg = shock_tube((1.0, 1.0, 0, 0, 0, 0.5, 1.0), (0.5, 0.5, 0, 0, 0, 0.5, 0.5),
                        resolution=50)
    assert isinstance(cfg.resistivity, jspmhd.switches.Constant)
    assert float(cfg.resistivity.alpha_max) == 1.0 and cfg.resistivity_signal == "velocity"
    _, cfg = shock_tube(resolution=50, resistivity_signal="shear")
    assert cfg.resistivity_signal == "shear"
    assert bw[1].resistivity_signal == "shear"  # Brio-Wu keeps its measured setting


RJ2A_FIELDS = ("rho", "P", "vx", "vy", "vz", "By", "Bz")


def _ryu_jones_2a_errors(factor, t_end=0.2):
    """L1 errors of a ryu-jones-2a run (resolution factor x the Brio-Wu one) against the
    exact solution at t_end, and those of the unevolved initial state."""
    from jspmhd.exact import mhd_riemann
    from jspmhd.simulation import run
    from jspmhd.validation import l1_error_1d

    spec = get_problem("ryu-jones-2a")
    p, cfg = spec.setup(spec.parameters["resolution"] * factor)
    rp = spec.riemann_problem(cfg)

    def exact(x):
        return mhd_riemann(rp["left"], rp["right"], rp["gamma"], x, t_end)

    final, _ = run(p, cfg, t_end, progress=False, log=None)
    return l1_error_1d(final, exact, RJ2A_FIELDS), l1_error_1d(p, exact, RJ2A_FIELDS)


def test_ryu_jones_2a_short_run_follows_the_exact_solution():
    """A coarse run (1/8 of the particles) to t = 0.05: every component, the transverse ones
    included, is far closer to the non-coplanar exact solution than the initial state is."""
    err, unevolved = _ryu_jones_2a_errors(0.125, t_end=0.05)
    for f in RJ2A_FIELDS:
        assert err[f] < 0.4 * unevolved[f], (f, err, unevolved)


@pytest.mark.slow
def test_ryu_jones_2a_converges_to_the_exact_solution():
    """Every component's L1 error against the non-coplanar exact solution falls when the
    resolution doubles (1/4, 1/2 and 1 times the Brio-Wu spacing's particle number)."""
    errors = [_ryu_jones_2a_errors(f)[0] for f in (0.25, 0.5, 1.0)]
    for coarse, fine in zip(errors, errors[1:]):
        for f in RJ2A_FIELDS:
            assert fine[f] < 0.8 * coarse[f], (f, errors)


def test_blast_wave_viscosity_default_and_override():
    """The blast wave defaults to the Cullen & Dehnen switch up to alpha = 2 (README); a given
    switch or config wins, and the shock tubes keep Morris & Monaghan."""
    from jspmhd.problems import blast_wave

    _, cfg = blast_wave(8)
    assert isinstance(cfg.viscosity, jspmhd.switches.CullenDehnen)
    assert float(cfg.viscosity.alpha_max) == 2.0
    _, cfg = blast_wave(8, viscosity=jspmhd.switches.MorrisMonaghan())
    assert isinstance(cfg.viscosity, jspmhd.switches.MorrisMonaghan)
    _, cfg = shock_tube(resolution=50)
    assert isinstance(cfg.viscosity, jspmhd.switches.MorrisMonaghan)


def test_make_particles_headroom_sizes_the_cells_for_h_growth():
    box = jspmhd.Box([0.0, 0.0], [1.0, 1.0], periodic=True)
    config = jspmhd.Config(box=box)
    x = jspmhd.lattice(box, 24)
    sizes = {}
    for growth in (1.25, 2.0):
        p, c = jspmhd.make_particles(config, x, 1.0 / x.shape[0], P=1.0,
                                     headroom=jspmhd.Headroom(h_growth=growth))
        cap = c.neighbours
        radius = cap.radius_factor * float(np.max(p.h))
        assert 1.0 / cap.cells_per_axis[0] >= growth * radius
        sizes[growth] = cap.cells_per_axis[0]
    assert sizes[2.0] < sizes[1.25]


def test_orszag_tang_headroom_runs_without_reallocation():
    """Reduced (32^2) form of the default run's figure: with the problem's `HEADROOM` the run
    to t_end compiles one step program (no re-allocation); with the general default the
    list re-allocates (so that the check can fail)."""
    from jspmhd.problems.orszag_tang import HEADROOM, orszag_tang

    events = {}
    for name, headroom in (("problem", HEADROOM), ("general", jspmhd.Headroom())):
        p, c = orszag_tang(32, headroom=headroom)
        logs = []
        jspmhd.run(p, c, 0.5, output_every=0.5, progress=False, log=logs.append)
        events[name] = [line for line in logs if "re-allocated" in line]
    assert events["problem"] == [] and len(events["general"]) >= 1, events


def test_shock_tube_headroom_skin_covers_the_first_steps():
    """A tube from a jump at rest: with ``TUBE_HEADROOM``'s skin the Sod run does not
    re-allocate in its first steps (where h changes fastest); with the general 3% skin its
    list overflows in step 1."""
    from jspmhd.problems.shock_tube import TUBE_HEADROOM

    events = {}
    for name, headroom in (("tube", TUBE_HEADROOM), ("general", jspmhd.Headroom())):
        p, c = shock_tube(headroom=headroom)
        assert c.neighbours.skin == (0.06 if name == "tube" else 0.03)
        logs = []
        jspmhd.run(p, c, 0.02, output_every=0.02, progress=False, log=logs.append)
        events[name] = [line for line in logs if "re-allocated" in line]
    assert events["tube"] == [] and len(events["general"]) >= 1, events


def _compiled_programs(fn):
    """Names of the XLA programs compiled while ``fn()`` runs (JAX's compile log)."""
    import logging

    import jax

    names = []

    class Collect(logging.Handler):
        def emit(self, record):
            message = record.getMessage()
            if message.startswith("Finished XLA compilation of "):
                names.append(message.split()[4])

    handler = Collect()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            fn()
    finally:
        logger.removeHandler(handler)
    return names


@pytest.mark.parametrize("setup", [lambda: brio_wu(150.0), lambda: field_loop(resolution=24),
                                   lambda: linear_wave("fast", resolution=40)],
                         ids=["brio-wu", "field-loop", "linear-wave"])
def test_setup_compiles_only_its_programs(setup):
    """A problem setup compiles its density pass (one per neighbour capacity tried, with
    the thermodynamics in it) and, for a lattice's density factor, one kernel sum, and no
    eager operation on the way: host values are built in numpy and moved with device_put
    (each eager jax.numpy operation compiled a program of its own, 10-60 ms in a fresh
    process; a dozen of them were ~0.3 s of a first setup). The sizes are used by no other
    test, so nothing comes from the session's in-memory caches."""
    names = _compiled_programs(setup)
    passes = [n for n in names if "density" in n]
    assert passes, names
    assert [n for n in names if n not in passes and n != "jit(_value_on_host)"] == [], names
