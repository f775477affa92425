"""Pictures: shock-tube profiles over the exact solution, 2D maps of any field, diagnostics."""

from __future__ import annotations

import numpy as np
import pytest

from jspmhd import exact, io, plotting
from jspmhd.cli import main
from jspmhd.problems.brio_wu import BRIO_WU_GAMMA, BRIO_WU_LEFT, BRIO_WU_RIGHT

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def brio_wu_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("plots") / "bw.h5"
    assert main(["run", "brio-wu", "--resolution", "300", "--t-end", "0.02",
                 "--output-every", "0.01", "--no-plot", "--quiet", "--out", str(out)]) == 0
    return out


def test_cli_run_records_the_riemann_problem(brio_wu_file):
    r = io.read(brio_wu_file, snapshots=False).attrs["riemann"]
    assert r == {"left": list(BRIO_WU_LEFT), "right": list(BRIO_WU_RIGHT),
                 "gamma": BRIO_WU_GAMMA, "x0": 0.0}


def test_shock_tube_plot_overlays_the_exact_solution(brio_wu_file, monkeypatch, tmp_path):
    seen = {}
    real = plotting.plot_profiles

    def spy(x, fields, *, exact=None, **kwargs):
        seen["exact"], seen["fields"], seen["x"] = exact, fields, x
        return real(x, fields, exact=exact, **kwargs)

    monkeypatch.setattr(plotting, "plot_profiles", spy)
    png = plotting.plot_snapshot(brio_wu_file, -1, out=tmp_path / "bw.png")
    assert (tmp_path / "bw.png").stat().st_size > 0 and png == str(tmp_path / "bw.png")
    assert set(seen["exact"]) == set(plotting.PROFILE_FIELDS)
    # the curves are the solver's at the snapshot's time, and the particles follow them
    s = io.read_snapshot(brio_wu_file, -1)
    xe, rho_e = seen["exact"]["rho"]
    ref = exact.mhd_riemann(BRIO_WU_LEFT, BRIO_WU_RIGHT, BRIO_WU_GAMMA, xe, s["time"])
    np.testing.assert_array_equal(rho_e, ref["rho"])
    free = ~np.asarray(s["fixed"])
    x = np.asarray(s["x"])[free, 0]
    err = np.mean(np.abs(np.interp(x, xe, rho_e) - np.asarray(s["rho"])[free]))
    assert err < 0.05, err
    # --no-exact draws the particles only
    assert main(["plot", str(brio_wu_file), "--no-exact", "--out",
                 str(tmp_path / "plain.png")]) == 0
    assert seen["exact"] is None


def test_exact_profiles_outside_the_solver_are_left_out():
    switch_off = {"left": [1, 1, 0, 0, 0, 0.75, 1, 0], "right": [0.125, 0.1, 0, 0, 0, 0.75,
                                                                 0, 0], "gamma": 2.0}
    assert plotting.exact_profiles(switch_off, np.linspace(-0.5, 0.5, 10), 0.1) == {}


def test_exact_profiles_of_a_non_coplanar_problem():
    non_coplanar = {"left": [1, 1, 0, 0, 0, 0.75, 1, 0], "right": [0.125, 0.1, 0, 0, 0, 0.75,
                                                                   0, 1], "gamma": 2.0}
    prof = plotting.exact_profiles(non_coplanar, np.linspace(-0.5, 0.5, 10), 0.1,
                                   plotting.PROFILE_FIELDS + plotting.PROFILE_FIELDS_3C)
    assert set(prof) == {"rho", "P", "vx", "vy", "By", "u", "vz", "Bz"}
    x, bz = prof["Bz"]
    assert bz[0] == 0.0 and bz[-1] == 1.0 and np.all(np.isfinite(bz))


def test_diagnostics_plot(brio_wu_file, tmp_path):
    assert main(["plot", str(brio_wu_file), "--diagnostics", "--out",
                 str(tmp_path / "d.png")]) == 0
    assert (tmp_path / "d.png").stat().st_size > 0


def test_maps_of_any_field_in_2d(tmp_path):
    out = tmp_path / "ot.h5"
    assert main(["run", "orszag-tang", "--resolution", "16", "--t-end", "0.01", "--no-plot",
                 "--quiet", "--out", str(out)]) == 0
    for field in ("rho", "divB", "alpha_B", "Bz"):
        assert main(["plot", str(out), "--field", field, "--nx", "32", "--out",
                     str(tmp_path / f"{field}.png")]) == 0
        assert (tmp_path / f"{field}.png").stat().st_size > 0
