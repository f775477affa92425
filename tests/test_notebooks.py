"""The validation notebooks execute top to bottom at reduced size (JSPMHD_NOTEBOOK_SMALL=1)
and what they compute is sane."""

from __future__ import annotations

import pytest
from conftest import cell_result, execute_notebook


def _execute(name: str) -> dict:
    """The ``result`` dict of the notebook's final cell, run at reduced size."""
    return cell_result(execute_notebook(name))


def test_brio_wu_notebook():
    errors = _execute("brio_wu")
    # 1/8 of the paper's resolution (178 particles per unit length on the left)
    bounds = {"rho": 0.04, "P": 0.07, "vx": 0.15, "vy": 0.2, "By": 0.1}
    for k, bound in bounds.items():
        assert 0 < errors[k] < bound, (k, errors[k])


def test_blast_wave_notebook():
    result = _execute("blast_wave")
    assert result["closest_pair"] > 0.2
    # 40 x 40 particles: the shock is broad, a loose check of where it is
    assert 0.25 < result["along"] < 0.42
    assert 0.25 < result["across"] < 0.42


def test_orszag_tang_notebook():
    result = _execute("orszag_tang")
    # no Borve term, R off: sum m de/dt = 0 pair by pair, and the evolved variable is e, so
    # the total is conserved to round-off through the whole run
    assert result["energy_error_conservative"] < 1e-12
    # the default: the Borve term's work taken from u, so the error is the cleaning's
    # parabolic loss: 1.6e-3 at 32^2, 1.1e-3 at 64^2, 8.9e-4 at 128^2
    assert result["energy_error"] < 4e-3
    assert 0.03 < result["rho_min"] < 0.2
    assert 0.25 < result["rho_max"] < 0.7  # 32^2: 0.34 (128^2 grid solution: 0.4956)


@pytest.mark.slow
def test_sarracen_notebook():
    """The sarracen notebook end to end (its checks run in the default set as
    tests/test_interop.py)."""
    pytest.importorskip("sarracen")
    result = _execute("sarracen")
    assert result["render_difference"] < 1e-6
    assert result["same_fields"]
    assert result["rho_difference"] < 1e-6
