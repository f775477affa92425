"""Shared fixtures: small disordered MHD states in 1, 2 and 3D."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import numpy as np
import pytest

# The default run compiles some hundreds of programs and runs most of them for a few steps
# on a few hundred particles: compiling is ~80% of its time. XLA's backend optimisation
# level 0 compiles them ~20% faster (the checks are the same; the code is slower to run).
# Set before JAX starts its backend; inherited by the notebook kernels and the subprocesses.
# JSPMHD_TEST_XLA_OPT=default tests the optimised code instead. Level 0 was seen to miscompute
# the resistive pair sum of a few particles in a 32^3 blast wave (test_blast_3d runs that
# validation optimised, in a subprocess that drops the flag).
if (os.environ.get("JSPMHD_TEST_XLA_OPT", "0") != "default"
        and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", "")):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=0").strip()

# The program store (`jspmhd._aot`) keys a traced program on the package's sources, not on
# functions a test patches at run time (monkeypatch): off, so that every test traces what it
# runs. tests/test_program_store.py turns it on in its own directories.
os.environ.setdefault("JSPMHD_PROGRAM_CACHE", "0")

import jspmhd  # noqa: E402

SHARED_REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference"
DATA = Path(__file__).resolve().parent / "data"
NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def execute_notebook(name: str, *, small: bool = True, timeout: int = 900):
    """Execute ``notebooks/<name>.ipynb`` top to bottom (with JSPMHD_NOTEBOOK_SMALL=1 if
    ``small``) and return it; skips if nbformat/nbclient are absent."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    old = os.environ.get("JSPMHD_NOTEBOOK_SMALL")
    if small:
        os.environ["JSPMHD_NOTEBOOK_SMALL"] = "1"
    os.environ.setdefault("MPLBACKEND", "Agg")
    try:
        nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    finally:
        if old is None:
            os.environ.pop("JSPMHD_NOTEBOOK_SMALL", None)
        else:
            os.environ["JSPMHD_NOTEBOOK_SMALL"] = old
    return nb


def cell_result(nb, index: int = -1):
    """The value (``ast.literal_eval`` of its text) that code cell ``index`` returned."""
    cell = [c for c in nb.cells if c.cell_type == "code"][index]
    out = [o for o in cell.get("outputs", []) if o.get("output_type") == "execute_result"]
    assert out, f"code cell {index} returned nothing"
    return ast.literal_eval(out[0]["data"]["text/plain"])


def energy_terms(p, d):
    """Per-particle m de/dt assembled from the returned rates (any energy variable), (N,)."""
    import jax.numpy as jnp

    B = p.Brho * d.rho[:, None]
    return p.m * (
        jnp.sum(p.v * d.dvdt, -1) + d.dudt + jnp.sum(B * d.dBrhodt, -1)
        + 0.5 * jnp.sum(p.Brho**2, -1) * d.drhodt
    )


def energy_residual(p, d, subtract_tensile_work=False) -> float:
    """|sum m de/dt| / sum |m de/dt| (optionally less the work of the tensile term)."""
    import jax.numpy as jnp

    terms = energy_terms(p, d)
    total = jnp.sum(terms)
    if subtract_tensile_work:
        total = total - jnp.sum(p.m * jnp.sum(p.v * d.dvdt_tensile, -1))
    return float(jnp.abs(total) / jnp.sum(jnp.abs(terms)))


def shared_reference(name: str) -> Path:
    """Path of a file in the shared reference folder; skips the test if it is absent."""
    path = SHARED_REFERENCE / name
    if not path.exists():
        pytest.skip(f"shared reference {name} not available")
    return path


def random_state(ndim, *, n_per_axis=None, periodic=True, seed=0, config_changes=None,
                 energy_variable="total", kernel="cubic", jitter=0.15, mass_spread=0.5):
    """A disordered state with non-uniform masses (hence h), random v, B, P and switches.

    Returns (particles, config).
    """
    rng = np.random.default_rng(seed)
    n1 = n_per_axis or {1: 64, 2: 12, 3: 8}[ndim]
    box = jspmhd.Box([0.0] * ndim, [1.0] * ndim, periodic=periodic)
    x = jspmhd.lattice(box, n1)
    n = len(x)
    x = x + rng.normal(scale=jitter / n1, size=x.shape)
    if periodic:
        x = np.mod(x, 1.0)
    m = rng.uniform(1 - mass_spread, 1 + mass_spread, n) / n
    changes = dict(config_changes or {})
    kern = jspmhd.kernels.get_kernel(kernel)
    cfg = jspmhd.Config(box=box, energy_variable=energy_variable, kernel=kern,
                        hfact=kern.default_hfact)
    if changes:
        cfg = cfg.replace(**changes)
    p, cfg = jspmhd.make_particles(
        cfg, x, m, v=rng.normal(size=(n, 3)), B=rng.normal(size=(n, 3)),
        P=rng.uniform(0.5, 2.0, n),
    )
    p = jspmhd.Particles(
        **{k: getattr(p, k) for k in ("x", "v", "m", "Brho", "energy", "h", "rho", "pressure",
                                      "fixed")},
        alpha=np.asarray(rng.uniform(0.1, 1.0, n)),
        alpha_B=np.asarray(rng.uniform(0.0, 1.0, n)),
        alpha_u=np.asarray(rng.uniform(0.0, 1.0, n)),
        energy_variable=energy_variable,
    )
    return jspmhd.astype(p, np.float64), cfg


# The test files that take longest, longest first (seconds summed over their tests in the
# default run on a 2-core machine, 2026-12-22: 99, 93, 89, 76, 58, 57, 57, 46, 42, 39, 37;
# the whole run sums to ~990 s). With ``--dist loadfile`` a file runs on one worker: they go
# to the workers first, so that no long file starts last and leaves one worker alone at the
# end. The other files follow in their usual order. A stale list only changes the order.
LONGEST_FIRST = (
    "test_sharding.py", "test_tune.py", "test_lagrangian.py", "test_neighbours.py",
    "test_density.py", "test_problems.py", "test_cleaning.py", "test_conservation.py",
    "test_pairs.py", "test_stability_options.py", "test_benchmarks.py",
)


def pytest_configure(config):
    # pytest-xdist would otherwise order the files by their number of tests
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # (stable)


@pytest.fixture(autouse=True, scope="module")
def _fresh_compilation_caches():
    """Drop JAX's compiled executables after each test module: the default run compiles
    hundreds of functions in one process, and keeping them all costs memory."""
    yield
    import jax

    jax.clear_caches()
