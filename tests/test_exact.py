"""Exact solutions: MHD Riemann problems (jspmhd.exact.mhd_riemann; coplanar and non-coplanar)
and linear waves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jspmhd.exact import (
    linear_wave,
    linear_wave_eigenvector,
    mhd_riemann,
    mhd_riemann_structure,
)

DATA = Path(__file__).resolve().parent / "data"

BRIO_WU = {
    "left": {"rho": 1.0, "P": 1.0, "vx": 0.0, "vy": 0.0, "By": 1.0},
    "right": {"rho": 0.125, "P": 0.1, "vx": 0.0, "vy": 0.0, "By": -1.0},
    "gamma": 2.0,
    "Bx": 0.75,
}
# reference-file speed names -> names in mhd_riemann_structure()["speeds"]
BRIO_WU_SPEED_NAMES = {
    "fastL_head": "fastL_head",
    "fastL_tail": "fastL_tail",
    "int_shock": "intL_shock",
    "slow_raref_head": "slowL_head",
    "slow_raref_tail": "slowL_tail",
    "contact": "contact",
    "slow_shock": "slowR_shock",
    "fastR_tail": "fastR_tail",
    "fastR_head": "fastR_head",
}
# a regular problem with nonzero vx and vy: fast shock, slow rarefaction, contact,
# slow shock, fast shock
REGULAR = {
    "left": {"rho": 1.0, "P": 1.0, "vx": 0.5, "vy": 0.2, "By": 0.8},
    "right": {"rho": 0.5, "P": 0.4, "vx": -0.3, "By": 1.2},
    "gamma": 5.0 / 3.0,
    "Bx": 1.0,
}
SOD = {"left": {"rho": 1.0, "P": 1.0, "Bx": 0.0}, "right": {"rho": 0.125, "P": 0.1, "Bx": 0.0},
       "gamma": 1.4}


def brio_wu_reference():
    return json.loads((DATA / "briowu_exact_states.json").read_text())


def brio_wu_profile():
    return np.loadtxt(DATA / "briowu_exact_t0.1_sub.csv", delimiter=",", skiprows=1)


# --- conserved variables and 1D MHD fluxes (mu0 = 1), independent of the solver ---------------


def conserved(s, gamma):
    """(rho, Mx, My, Mz, E, By, Bz) of a state dict (values may be arrays)."""
    rho = s["rho"]
    v2 = s["vx"] ** 2 + s["vy"] ** 2 + s["vz"] ** 2
    b2 = s["Bx"] ** 2 + s["By"] ** 2 + s["Bz"] ** 2
    E = s["P"] / (gamma - 1) + 0.5 * rho * v2 + 0.5 * b2
    return np.array([rho, rho * s["vx"], rho * s["vy"], rho * s["vz"], E, s["By"], s["Bz"]])


def flux(s, gamma):
    """x-flux of (rho, Mx, My, Mz, E, By, Bz)."""
    rho, vx, vy, vz = s["rho"], s["vx"], s["vy"], s["vz"]
    Bx, By, Bz = s["Bx"], s["By"], s["Bz"]
    b2 = Bx**2 + By**2 + Bz**2
    pt = s["P"] + 0.5 * b2
    E = s["P"] / (gamma - 1) + 0.5 * rho * (vx**2 + vy**2 + vz**2) + 0.5 * b2
    vB = vx * Bx + vy * By + vz * Bz
    return np.array([
        rho * vx, rho * vx**2 + pt - Bx**2, rho * vx * vy - Bx * By, rho * vx * vz - Bx * Bz,
        (E + pt) * vx - Bx * vB, vx * By - vy * Bx, vx * Bz - vz * Bx,
    ])


def solve(problem, x, t, **kw):
    return mhd_riemann(problem["left"], problem["right"], problem["gamma"], x, t,
                       Bx=problem.get("Bx"), **kw)


def structure(problem):
    return mhd_riemann_structure(problem["left"], problem["right"], problem["gamma"],
                                 Bx=problem.get("Bx"))


# --- Brio-Wu -------------------------------------------------------------------------------------


def test_briowu_plateaus_speeds_positions():
    ref = brio_wu_reference()
    st = structure(BRIO_WU)
    assert [w["kind"] for w in st["waves"]] == [
        "fast_rarefaction", "intermediate_shock", "slow_rarefaction", "contact", "slow_shock",
        "fast_rarefaction",
    ]
    assert len(st["states"]) == len(ref["states"])
    for ours, (name, theirs) in zip(st["states"], ref["states"].items()):
        for q, value in theirs.items():
            assert ours[q] == pytest.approx(value, abs=1e-8), (name, q)
        assert ours["vz"] == 0.0 and ours["Bz"] == 0.0 and ours["Bx"] == 0.75
    for ref_name, name in BRIO_WU_SPEED_NAMES.items():
        speed = st["speeds"][name]
        assert speed == pytest.approx(ref["wave_speeds"][ref_name], abs=1e-8), ref_name
        position = ref["x0"] + speed * ref["t"]
        assert position == pytest.approx(ref["positions_t0.1"][ref_name], abs=1e-8), ref_name
    # the compound wave: the intermediate shock's downstream state is slow-sonic
    assert st["speeds"]["intL_shock"] == pytest.approx(st["speeds"]["slowL_head"], abs=1e-12)


def test_briowu_profile_matches_reference():
    ref = brio_wu_reference()
    data = brio_wu_profile()
    x = data[:, 0]
    sol = solve(BRIO_WU, x, ref["t"])
    jumps = [ref["positions_t0.1"][k] for k in ("int_shock", "contact", "slow_shock")]
    away = np.all(np.abs(x[:, None] - np.array(jumps)[None, :]) > 1e-4, axis=1)
    for j, q in enumerate(("rho", "P", "vx", "vy", "By"), start=1):
        err = np.abs(sol[q] - data[:, j])
        assert err[away].max() < 1e-8, q  # the file holds 10 significant digits
    assert np.all(sol["Bx"] == 0.75) and np.all(sol["vz"] == 0.0) and np.all(sol["Bz"] == 0.0)
    # volume-weighted L1 over |x| < 0.45, as used for the particle runs
    inside = np.abs(x) < 0.45
    l1 = np.mean(np.abs(sol["rho"] - data[:, 1])[inside])
    assert l1 < 1e-9


def test_briowu_symmetries():
    """Mirror image, reversed field and a rotated field plane give the same solution."""
    x = np.linspace(-0.5, 0.5, 801)
    base = solve(BRIO_WU, x, 0.1)
    mirrored = mhd_riemann(BRIO_WU["right"], BRIO_WU["left"], 2.0, -x, 0.1, Bx=-0.75)
    flipped = mhd_riemann({**BRIO_WU["left"], "By": -1.0}, {**BRIO_WU["right"], "By": 1.0}, 2.0,
                          x, 0.1, Bx=-0.75)
    c, s = np.cos(0.3), np.sin(0.3)
    rotated = mhd_riemann({**BRIO_WU["left"], "By": c, "Bz": s},
                          {**BRIO_WU["right"], "By": -c, "Bz": -s}, 2.0, x, 0.1, Bx=0.75)
    for q in ("rho", "P", "vx", "vy", "By"):
        np.testing.assert_allclose(mirrored[q] * (-1 if q == "vx" else 1), base[q], atol=1e-12)
        np.testing.assert_allclose(flipped[q] * (-1 if q == "By" else 1), base[q], atol=1e-12)
    np.testing.assert_allclose(rotated["By"], c * base["By"], atol=1e-12)
    np.testing.assert_allclose(rotated["Bz"], s * base["By"], atol=1e-12)
    np.testing.assert_allclose(rotated["vz"], s * base["vy"], atol=1e-12)
    names = [w["name"] for w in mhd_riemann_structure(BRIO_WU["right"], BRIO_WU["left"], 2.0,
                                                       Bx=-0.75)["waves"]]
    assert names == ["fastL", "slowL", "contact", "slowR", "intR", "fastR"]


def test_time_zero_and_shapes():
    x = np.linspace(-1, 1, 12).reshape(3, 4)
    init = solve(BRIO_WU, x, 0.0, x0=0.1)
    np.testing.assert_array_equal(init["rho"], np.where(x < 0.1, 1.0, 0.125))
    np.testing.assert_array_equal(init["By"], np.where(x < 0.1, 1.0, -1.0))
    later = solve(BRIO_WU, x, 0.2, x0=0.1)
    assert set(later) == {"rho", "P", "vx", "vy", "vz", "Bx", "By", "Bz"}
    assert all(v.shape == (3, 4) and v.dtype == np.float64 for v in later.values())
    # sequences (rho, P, vx, vy, vz, Bx, By, Bz) give the same as dicts
    seq = mhd_riemann((1, 1, 0, 0, 0, 0.75, 1, 0), (0.125, 0.1, 0, 0, 0, 0.75, -1, 0), 2.0, x,
                      0.2, x0=0.1)
    np.testing.assert_array_equal(seq["rho"], later["rho"])


# --- hydrodynamics -------------------------------------------------------------------------------


def test_sod_star_state():
    st = structure(SOD)
    assert [w["kind"] for w in st["waves"]] == ["fast_rarefaction", "contact", "fast_shock"]
    left_star = st["states"][1]
    assert left_star["P"] == pytest.approx(0.30313, abs=1e-5)
    assert left_star["vx"] == pytest.approx(0.92745, abs=1e-5)
    assert st["speeds"]["contact"] == pytest.approx(0.92745, abs=1e-5)
    assert st["states"][2]["P"] == pytest.approx(left_star["P"], abs=1e-13)


def test_sod_rarefaction_is_exact_and_bx_is_passive():
    """Inside the fan: the closed form of Toro (2009) eq. 4.56; a normal field alone changes
    nothing (Bt = 0, sound faster than Alfven)."""
    gamma, aL = 1.4, np.sqrt(1.4)
    st = structure(SOD)
    xi = np.linspace(st["speeds"]["fastL_head"], st["speeds"]["fastL_tail"], 200)[1:-1]
    sol = solve(SOD, xi, 1.0)
    base = 2 / (gamma + 1) + (gamma - 1) / ((gamma + 1) * aL) * (0.0 - xi)
    np.testing.assert_allclose(sol["rho"], base ** (2 / (gamma - 1)), rtol=1e-12)
    np.testing.assert_allclose(sol["vx"], 2 / (gamma + 1) * (aL + xi), rtol=1e-12)
    np.testing.assert_allclose(sol["P"], base ** (2 * gamma / (gamma - 1)), rtol=1e-12)
    x = np.linspace(-0.5, 0.5, 501)
    with_bx = mhd_riemann({"rho": 1.0, "P": 1.0}, {"rho": 0.125, "P": 0.1}, 1.4, x, 0.2, Bx=0.3)
    plain = solve(SOD, x, 0.2)
    for q in ("rho", "P", "vx"):
        np.testing.assert_allclose(with_bx[q], plain[q], atol=1e-13)


# --- conservation --------------------------------------------------------------------------------


@pytest.mark.parametrize("problem", [REGULAR, BRIO_WU], ids=["regular", "brio_wu"])
def test_rankine_hugoniot_across_discontinuities(problem):
    gamma = problem["gamma"]
    st = structure(problem)
    states = st["states"]
    checked = 0
    for w in st["waves"]:
        lo, hi = w["speeds"]
        if lo != hi:
            continue
        a, b = states[w["left_state"]], states[w["right_state"]]
        jump = flux(b, gamma) - flux(a, gamma) - lo * (conserved(b, gamma) - conserved(a, gamma))
        assert np.max(np.abs(jump)) < 1e-10, w["name"]
        checked += 1
    assert checked >= 3


def test_regular_problem_structure():
    st = structure(REGULAR)
    assert [w["kind"] for w in st["waves"]] == [
        "fast_shock", "slow_rarefaction", "contact", "slow_shock", "fast_shock",
    ]
    speeds = [s for w in st["waves"] for s in w["speeds"]]
    assert np.all(np.diff(speeds) >= 0)
    contact = st["waves"][2]
    a, b = st["states"][contact["left_state"]], st["states"][contact["right_state"]]
    for q in ("vx", "vy", "P", "By"):
        assert a[q] == pytest.approx(b[q], abs=1e-12), q
    assert a["rho"] != pytest.approx(b["rho"], abs=1e-3)


def test_rotational_discontinuity_without_compound_wave():
    """A 180-degree rotational discontinuity (cA > a: no slow-sonic intermediate shock, so no
    compound wave) is returned as such: speed vx + cA, Walen relation [vt] = -[Bt]/sqrt(rho)."""
    left = {"rho": 1.0, "P": 1.0, "By": 1.0}
    right = {"rho": 1.0, "P": 1.0, "vy": 2.0, "By": -1.0}
    st = mhd_riemann_structure(left, right, 5 / 3, Bx=2.0)
    assert [w["name"] for w in st["waves"]] == ["contact", "rotR"]
    assert st["speeds"]["rotR"] == pytest.approx(2.0, abs=1e-14)
    a, b = st["states"][1], st["states"][2]
    jump = flux(b, 5 / 3) - flux(a, 5 / 3) - 2.0 * (conserved(b, 5 / 3) - conserved(a, 5 / 3))
    assert np.max(np.abs(jump)) < 1e-13


def _gauss_integral(f, lo, hi, panels=16, order=16):
    nodes, weights = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(lo, hi, panels + 1)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * np.diff(edges)
    x = (mid[:, None] + half[:, None] * nodes[None, :]).ravel()
    w = (half[:, None] * weights[None, :]).ravel()
    return np.sum(w * f(x), axis=-1)


@pytest.mark.parametrize("problem", [REGULAR, BRIO_WU, SOD], ids=["regular", "brio_wu", "sod"])
def test_integral_conservation(problem):
    """int U(x, t) dx over [-X, X] = X (U_L + U_R) - t (F_R - F_L): exact per piece (plateaus
    analytically, rarefaction fans by Gauss quadrature), so this tests the fans too."""
    gamma, t, X = problem["gamma"], 0.1, 1.0
    st = structure(problem)
    sL, sR = st["states"][0], st["states"][-1]
    pieces, prev = 0.0, -X
    for w in st["waves"]:
        lo, hi = (t * s for s in w["speeds"])
        pieces = pieces + conserved(st["states"][w["left_state"]], gamma) * (lo - prev)
        if hi > lo:
            pieces = pieces + _gauss_integral(lambda x: conserved(solve(problem, x, t), gamma),
                                              lo, hi)
        prev = hi
    pieces = pieces + conserved(sR, gamma) * (X - prev)
    expected = X * (conserved(sL, gamma) + conserved(sR, gamma)) - t * (
        flux(sR, gamma) - flux(sL, gamma))
    np.testing.assert_allclose(pieces, expected, rtol=0, atol=1e-10)


# --- Bx = 0: magnetosonic waves only -------------------------------------------------------------


def test_perpendicular_field():
    """Bx = 0: Bt/rho is frozen in, P_total is continuous at the (tangential) contact, and the
    solution is the Bx -> 0 limit of the general solver."""
    left = {"rho": 1.0, "P": 1.0, "vy": 0.3, "By": 1.0}
    right = {"rho": 0.125, "P": 0.1, "Bz": 0.5}
    st = mhd_riemann_structure(left, right, 1.4, Bx=0.0)
    assert [w["kind"] for w in st["waves"]] == ["fast_rarefaction", "contact", "fast_shock"]
    s = st["states"]
    assert s[1]["By"] / s[1]["rho"] == pytest.approx(1.0, abs=1e-13)
    assert s[2]["Bz"] / s[2]["rho"] == pytest.approx(0.5 / 0.125, abs=1e-12)
    assert s[1]["vy"] == 0.3 and s[2]["vy"] == 0.0
    pt = [s[i]["P"] + 0.5 * (s[i]["By"] ** 2 + s[i]["Bz"] ** 2) for i in (1, 2)]
    assert pt[0] == pytest.approx(pt[1], abs=1e-13)
    shock = st["waves"][2]
    jump = flux(s[3], 1.4) - flux(s[2], 1.4) - shock["speeds"][0] * (
        conserved(s[3], 1.4) - conserved(s[2], 1.4))
    assert np.max(np.abs(jump)) < 1e-12
    x = np.linspace(-0.5, 0.5, 1001)
    a = mhd_riemann(left | {"vy": 0.0}, right | {"Bz": 0.0, "By": 0.5}, 5 / 3, x, 0.1, Bx=0.0)
    b = mhd_riemann(left | {"vy": 0.0}, right | {"Bz": 0.0, "By": 0.5}, 5 / 3, x, 0.1, Bx=1e-3)
    assert np.mean(np.abs(a["rho"] - b["rho"])) < 1e-4


# --- bad input and unsupported cases -------------------------------------------------------------


@pytest.mark.parametrize(
    ("left", "right", "kwargs", "match"),
    [
        ({"rho": 1, "P": 1, "Bx": 0.5}, {"rho": 1, "P": 1, "Bx": 0.6}, {}, "Bx"),
        ({"rho": 1, "P": 1, "Bx": 0.5}, {"rho": 1, "P": 1}, {"Bx": 0.6}, "Bx"),
        ({"rho": -1, "P": 1}, {"rho": 1, "P": 1}, {"Bx": 0.5}, "rho"),
        ({"rho": 1, "P": 1}, {"rho": 1, "P": 0.0}, {"Bx": 0.5}, "pressure P"),
        ({"rho": 1, "P": 1, "Bq": 1}, {"rho": 1, "P": 1}, {"Bx": 0.5}, "Bq"),
        ((1, 1, 0), (1, 1, 0), {"Bx": 0.5}, "rho, P, vx"),
    ],
)
def test_bad_input_raises(left, right, kwargs, match):
    with pytest.raises(ValueError, match=match):
        mhd_riemann(left, right, 5 / 3, np.zeros(3), 0.1, **kwargs)
    with pytest.raises(ValueError, match=match):
        mhd_riemann_structure(left, right, 5 / 3, **kwargs)


def test_negative_time_raises():
    with pytest.raises(ValueError, match="t"):
        solve(BRIO_WU, np.zeros(3), -1.0)


@pytest.mark.parametrize(
    ("left", "right", "Bx"),
    [
        ({"rho": 1, "P": 1, "By": 0.7}, {"rho": 0.3, "P": 0.2}, 0.7),  # switch-on/off
        ({"rho": 1, "P": 1}, {"rho": 1, "P": 1, "vy": 1.0}, 0.7),  # switch-on from Bt = 0
        ({"rho": 1, "P": 1}, {"rho": 1, "P": 1, "Bz": 0.5, "vy": 0.3}, 0.7),  # 3D switch-on
        ({"rho": 1, "P": 1, "By": 1}, {"rho": 0.8, "P": 0.8, "By": -1}, 0.75),  # continuum
    ],
    ids=["bt_zero_one_side", "bt_zero_shear", "bt_zero_one_side_3d", "weak_brio_wu"],
)
def test_unsupported_raise_not_implemented(left, right, Bx):
    with pytest.raises(NotImplementedError, match="mhd_riemann"):
        mhd_riemann_structure(left, right, 2.0, Bx=Bx)


# --- linear waves --------------------------------------------------------------------------------

ATHENA = {"rho": 1.0, "P": 0.6, "B": (1.0, np.sqrt(2.0), 0.5), "gamma": 5.0 / 3.0}
S2, N5 = np.sqrt(2.0), 6.0 * np.sqrt(5.0)
# linear_waves.md, primitive (rho, vx, vy, vz, P, By, Bz), right-going
ATHENA_TABLE = {
    "fast": (2.0, np.array([6, 12, -4 * S2, -2, 6, 8 * S2, 4]) / N5),
    "alfven": (1.0, np.array([0, 0, 1, -2 * S2, 0, -1, 2 * S2]) / 3.0),
    "slow": (0.5, np.array([12, 6, 8 * S2, 4, 12, -4 * S2, -2]) / N5),
    "entropy": (0.0, np.array([1, 0, 0, 0, 0, 0, 0.0])),
}
ORDER = ("rho", "vx", "vy", "vz", "P", "By", "Bz")


def as_vector(R):
    return np.array([R[k] for k in ORDER])


def primitive_jacobian(rho, vx, P, B, gamma):
    """A(W) of W_t + A W_x = 0 for W = (rho, vx, vy, vz, P, By, Bz), Bx constant."""
    Bx, By, Bz = B
    return np.array([
        [vx, rho, 0, 0, 0, 0, 0],
        [0, vx, 0, 0, 1 / rho, By / rho, Bz / rho],
        [0, 0, vx, 0, 0, -Bx / rho, 0],
        [0, 0, 0, vx, 0, 0, -Bx / rho],
        [0, gamma * P, 0, 0, vx, 0, 0],
        [0, By, -Bx, 0, 0, vx, 0],
        [0, Bz, 0, -Bx, 0, 0, vx],
    ], dtype=float)


@pytest.mark.parametrize("kind", ["fast", "alfven", "slow", "entropy"])
def test_eigenvectors_match_athena_table(kind):
    speed, R = linear_wave_eigenvector(kind, **ATHENA)
    ref_speed, ref = ATHENA_TABLE[kind]
    assert speed == pytest.approx(ref_speed, abs=1e-14)
    np.testing.assert_allclose(as_vector(R), ref, atol=1e-14)
    assert R["Bx"] == 0.0
    speed_l, R_l = linear_wave_eigenvector(kind, **ATHENA, direction=-1)
    assert speed_l == -speed
    flip = np.ones(7)
    if kind in ("fast", "slow"):
        flip[1:4] = -1  # velocities flip
    elif kind == "alfven":
        flip[5:7] = -1  # (By, Bz) flip
    np.testing.assert_allclose(as_vector(R_l), flip * ref, atol=1e-14)


def test_eigenvectors_of_primitive_jacobian():
    rng = np.random.default_rng(3)
    backgrounds = [dict(ATHENA, B=tuple(ATHENA["B"]))]
    backgrounds += [
        {"rho": rng.uniform(0.2, 3), "P": rng.uniform(0.1, 2), "gamma": g,
         "B": tuple(rng.normal(size=3))} for g in (5 / 3, 1.4, 2.0)
    ]
    backgrounds += [  # Bt = 0 with a > cA and a < cA; Bx < 0
        {"rho": 1.0, "P": 1.0, "gamma": 5 / 3, "B": (0.5, 0.0, 0.0)},
        {"rho": 1.0, "P": 0.1, "gamma": 5 / 3, "B": (-2.0, 0.0, 0.0)},
        {"rho": 1.0, "P": 0.1, "gamma": 5 / 3, "B": (-2.0, 0.3, -0.4)},
    ]
    for bg in backgrounds:
        for vx0 in (0.0, 0.7):
            A = primitive_jacobian(bg["rho"], vx0, bg["P"], bg["B"], bg["gamma"])
            for kind in ("fast", "alfven", "slow", "entropy"):
                for direction in (1, -1):
                    speed, R = linear_wave_eigenvector(kind, **bg, direction=direction)
                    r = as_vector(R)
                    assert np.linalg.norm(r) > 0.1
                    residual = A @ r - (vx0 + speed) * r
                    assert np.max(np.abs(residual)) < 1e-12, (kind, direction, bg)


@pytest.mark.parametrize(("kind", "period"), [("fast", 0.5), ("alfven", 1.0), ("slow", 2.0)])
def test_linear_wave_travels_and_returns(kind, period):
    x = np.linspace(0, 1, 64, endpoint=False)
    args = {"amplitude": 1e-6, "rho0": 1.0, "P0": 0.6, "B0": ATHENA["B"], "gamma": 5 / 3}
    q0 = linear_wave(kind, x, 0.0, **args)
    qT = linear_wave(kind, x, period, **args)
    q_quarter = linear_wave(kind, x, 0.25 * period, **args)
    speed, R = linear_wave_eigenvector(kind, 1.0, 0.6, ATHENA["B"], 5 / 3)
    for k in ("rho", "vx", "vy", "vz", "P", "Bx", "By", "Bz"):
        np.testing.assert_allclose(qT[k], q0[k], atol=1e-17)
        background = {"rho": 1.0, "P": 0.6, "Bx": 1.0, "By": np.sqrt(2), "Bz": 0.5}.get(k, 0.0)
        expected = background + 1e-6 * R[k] * np.sin(2 * np.pi * (x - 0.25))
        np.testing.assert_allclose(q_quarter[k], expected, atol=1e-17)


def test_entropy_wave_is_advected():
    x = np.linspace(0, 2, 50)
    q = linear_wave("entropy", x, 0.3, amplitude=0.01, rho0=1.0, P0=0.6, B0=(1, 0, 0),
                    gamma=5 / 3, wavelength=2.0, v0=1.0)
    np.testing.assert_allclose(q["rho"], 1 + 0.01 * np.sin(np.pi * (x - 0.3)), atol=1e-15)
    np.testing.assert_allclose(q["vx"], 1.0)
    np.testing.assert_allclose(q["P"], 0.6)
    with pytest.raises(ValueError, match="kind"):
        linear_wave_eigenvector("sound", **ATHENA)


# --- non-coplanar problems: the regular seven-wave solution --------------------------------------

_C = 1.0 / np.sqrt(4.0 * np.pi)
RJ2A = {  # Ryu & Jones (1995) test 2a, B in units mu0 = 1
    "left": {"rho": 1.08, "P": 0.95, "vx": 1.2, "vy": 0.01, "vz": 0.5, "By": 3.6 * _C,
             "Bz": 2.0 * _C},
    "right": {"rho": 1.0, "P": 1.0, "By": 4.0 * _C, "Bz": 2.0 * _C},
    "gamma": 5.0 / 3.0,
    "Bx": 2.0 * _C,
}
# tangential fields at 90 degrees, rarefactions on both sides of a left-moving contact
TWISTED = {
    "left": {"rho": 1.0, "P": 1.0, "By": 1.0},
    "right": {"rho": 0.2, "P": 0.1, "vz": 0.3, "Bz": 1.0},
    "gamma": 5.0 / 3.0,
    "Bx": 0.7,
}
# parallel fields, tangential velocity out of their plane: rotations on both sides
SHEARED = {"left": {"rho": 1.0, "P": 1.0, "By": 1.0, "vz": 1.0},
           "right": {"rho": 1.0, "P": 1.0, "By": 1.0}, "gamma": 5.0 / 3.0, "Bx": 0.5}
NONCOPLANAR = [RJ2A, TWISTED, SHEARED]
NONCOPLANAR_IDS = ["rj2a", "twisted", "sheared"]


def test_ryu_jones_2a_structure_and_published_densities():
    ref = json.loads((DATA / "ryujones_2a.json").read_text())
    st = structure(RJ2A)
    assert [w["kind"] for w in st["waves"]] == ref["wave_kinds"]
    speeds = [w["speeds"][0] for w in st["waves"]]
    assert np.all(np.diff(speeds) > 0.1)
    rho = [s["rho"] for s in st["states"]]
    # plateaus: L | 1 | 2 (= 1 across rotL) | 3 | 4 | 5 | 6 (= 5 across rotR) | R
    assert rho[1] == pytest.approx(rho[2], abs=1e-14)
    assert rho[5] == pytest.approx(rho[6], abs=1e-14)
    np.testing.assert_allclose([rho[1], rho[3], rho[4], rho[5]],
                               ref["plateau_density_4_digits"], rtol=0, atol=5e-5)


@pytest.mark.parametrize("problem", NONCOPLANAR, ids=NONCOPLANAR_IDS)
def test_noncoplanar_jump_conditions(problem):
    """Every discontinuity satisfies the Rankine-Hugoniot conditions of the conservation laws;
    the rotational ones keep rho, P, vx and |Bt|, move at vx -+ cA and obey the Walen relation
    [v_t] = +- sign(Bx) [B_t]/sqrt(rho); the contact joins vx, vy, vz, P, By, Bz."""
    gamma, bx = problem["gamma"], problem["Bx"]
    st = structure(problem)
    states, rotations = st["states"], 0
    for w in st["waves"]:
        a, b = states[w["left_state"]], states[w["right_state"]]
        lo, hi = w["speeds"]
        if lo == hi:
            jump = flux(b, gamma) - flux(a, gamma) - lo * (conserved(b, gamma)
                                                           - conserved(a, gamma))
            assert np.max(np.abs(jump)) < 1e-10, w["name"]
        if w["kind"] == "rotational":
            rotations += 1
            for q in ("rho", "P", "vx"):
                assert b[q] == pytest.approx(a[q], rel=1e-14, abs=1e-14), (w["name"], q)
            assert np.hypot(b["By"], b["Bz"]) == pytest.approx(np.hypot(a["By"], a["Bz"]),
                                                               rel=1e-13)
            s = -1.0 if w["side"] == "L" else 1.0
            assert lo == pytest.approx(a["vx"] + s * abs(bx) / np.sqrt(a["rho"]), rel=1e-14)
            for v, B in (("vy", "By"), ("vz", "Bz")):
                walen = -s * np.sign(bx) * (b[B] - a[B]) / np.sqrt(a["rho"])
                assert b[v] - a[v] == pytest.approx(walen, abs=1e-13), (w["name"], v)
            assert 0.0 < abs(w["angle"]) <= np.pi
        if w["kind"] == "contact":
            for q in ("vx", "vy", "vz", "P", "By", "Bz"):
                assert b[q] == pytest.approx(a[q], abs=1e-11), q
    assert rotations == 2


@pytest.mark.parametrize("problem", NONCOPLANAR, ids=NONCOPLANAR_IDS)
def test_noncoplanar_integral_conservation(problem):
    test_integral_conservation(problem)


def test_noncoplanar_symmetries():
    """Turning all tangential vectors about x by an angle turns the solution; the mirror
    x -> -x (states swapped, vx -> -vx, Bx -> -Bx) mirrors it."""
    x = np.linspace(-0.6, 0.6, 1201)
    base = solve(RJ2A, x, 0.2)
    c, s = np.cos(0.7), np.sin(0.7)

    def turn(st):
        out = dict(st)
        for a, b in (("vy", "vz"), ("By", "Bz")):
            out[a] = c * st.get(a, 0.0) - s * st.get(b, 0.0)
            out[b] = s * st.get(a, 0.0) + c * st.get(b, 0.0)
        return out

    turned = solve(RJ2A | {"left": turn(RJ2A["left"]), "right": turn(RJ2A["right"])}, x, 0.2)
    np.testing.assert_allclose(turned["By"], c * base["By"] - s * base["Bz"], atol=1e-10)
    np.testing.assert_allclose(turned["vz"], s * base["vy"] + c * base["vz"], atol=1e-10)
    np.testing.assert_allclose(turned["rho"], base["rho"], atol=1e-10)

    def flip(st):
        return st | {"vx": -st.get("vx", 0.0)}

    mirrored = solve(RJ2A | {"left": flip(RJ2A["right"]), "right": flip(RJ2A["left"]),
                             "Bx": -RJ2A["Bx"]}, -x, 0.2)
    for q in ("rho", "P", "vy", "vz", "By", "Bz"):
        inside = np.abs(np.diff(base[q], prepend=base[q][0])) < 1e-3  # away from jumps
        np.testing.assert_allclose(mirrored[q][inside], base[q][inside], atol=1e-10)
    np.testing.assert_allclose(mirrored["vx"][inside], -base["vx"][inside], atol=1e-10)


def test_noncoplanar_tends_to_coplanar_regular_solution():
    """A 1e-6 out-of-plane field turns the coplanar regular problem into a non-coplanar one
    with the same solution to O(1e-6) (rotations by ~1e-6 rad)."""
    x = np.linspace(-0.5, 0.5, 2001)
    plain = solve(REGULAR, x, 0.1)
    tilted = REGULAR | {"right": REGULAR["right"] | {"Bz": 1e-6}}
    st = structure(tilted)
    assert [w["kind"] for w in st["waves"] if w["kind"] != "rotational"] == [
        "fast_shock", "slow_rarefaction", "contact", "slow_shock", "fast_shock"]
    assert max(abs(w["angle"]) for w in st["waves"] if w["kind"] == "rotational") < 1e-5
    near = solve(tilted, x, 0.1)
    for q in ("rho", "P", "vx", "vy", "By"):
        assert np.mean(np.abs(near[q] - plain[q])) < 1e-5, q


def test_noncoplanar_solve_is_fast():
    import time

    from jspmhd.exact import _riemann

    _riemann._solve_parsed.cache_clear()
    x = np.linspace(-0.6, 0.6, 4000)
    start = time.perf_counter()
    solve(RJ2A, x, 0.2)
    assert time.perf_counter() - start < 0.1
