"""The Lagrangian notebook executes top to bottom and shows round-off agreement."""

from conftest import cell_result, execute_notebook


def test_lagrangian_notebook_runs():
    nb = execute_notebook("lagrangian", small=False)
    # the cell with the 1D/2D/3D table returns the worst relative error
    assert float(cell_result(nb, 2)) < 1e-11
    assert float(cell_result(nb, 1)) < 1e-11
