"""jspmhd: differentiable smoothed particle magnetohydrodynamics in JAX.

Importing the package enables float64 (``jax_enable_x64``) on CPU, and leaves float32 the
default on accelerators (GPUs); ``JSPMHD_FLOAT32=1`` or ``JSPMHD_FLOAT64=1`` choose either
anywhere. float32 runs are also possible with x64 on by building the state and config in
float32 (``jspmhd.astype(tree, jnp.float32)``).
"""

import os
import time as _time

_IMPORT_START = _time.perf_counter()  # the CLI's closing time table reports the imports

import jax  # noqa: E402

# XLA:CPU defaults, added to XLA_FLAGS unless the user set the flag, or asked us not to
# (JSPMHD_XLA_FLAGS=keep); only effective before JAX has created its CPU backend:
# - YNNPACK fusions off: they turn the neighbour sums of the force loop into one slow
#   library call (measured 2x slower for the whole right-hand side);
# - the classic loop emitters instead of the MLIR fusion emitters: they compile the
#   right-hand side ~25% faster and the code is no slower (Orszag-Tang 128^2 from the CLI,
#   cold cache, two pairs: compile 29.4 -> 21.8 s, whole run 87 -> 70 s; two test files
#   at the tests' optimisation level 0: 132 -> 70 s).
_XLA_CPU_DEFAULTS = {
    "ynn_fusion": "--xla_cpu_experimental_ynn_fusion_type=",
    "use_fusion_emitters": "--xla_cpu_use_fusion_emitters=false",
}
if os.environ.get("JSPMHD_XLA_FLAGS", "") != "keep":
    for _key, _flag in _XLA_CPU_DEFAULTS.items():
        if _key not in os.environ.get("XLA_FLAGS", ""):
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()


def _accelerator_plugin_installed() -> bool:
    """Whether a JAX GPU/TPU plugin is installed (without starting a backend)."""
    import importlib.util

    return any(importlib.util.find_spec(name) is not None
               for name in ("jax_plugins", "jax_cuda12_plugin", "jax_cuda13_plugin", "libtpu"))


def _multi_process_job() -> bool:
    """Whether the environment describes a multi-process job (JAX's variables, SLURM, MPI)."""
    env = os.environ

    def more_than_one(name):
        try:
            return int(env.get(name, "1")) > 1
        except ValueError:
            return False

    return bool(env.get("JAX_COORDINATOR_ADDRESS")) or any(
        more_than_one(n) for n in ("JAX_NUM_PROCESSES", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"))


def _float64_by_default() -> bool:
    """float64 on CPU; float32 on accelerators (GPUs run float64 at a fraction of the speed),
    unless ``JSPMHD_FLOAT32=1`` or ``JSPMHD_FLOAT64=1`` says otherwise."""
    if os.environ.get("JSPMHD_FLOAT32", "0") == "1":
        return False
    if os.environ.get("JSPMHD_FLOAT64", "0") == "1":
        return True
    platforms = os.environ.get("JAX_PLATFORMS", "") or str(jax.config.jax_platforms or "")
    if platforms.split(",")[0].strip().lower() == "cpu":
        return True
    if not _accelerator_plugin_installed():  # CPU only (the backend is not started, so that
        return True                          # jax.distributed.initialize may still run)
    if _multi_process_job():  # an accelerator job of several processes: the backend must
        return False          # wait for jax.distributed.initialize
    try:
        return jax.default_backend() == "cpu"
    except RuntimeError:  # no backend at all: let JAX report it at first use
        return True


if _float64_by_default():
    jax.config.update("jax_enable_x64", True)


def default_dtype() -> str:
    """The float dtype new states get: ``"float64"`` if JAX's 64-bit mode is on (the default
    on CPU), else ``"float32"`` (the default on GPUs)."""
    return "float64" if jax.config.jax_enable_x64 else "float32"



def _enable_compilation_cache() -> None:
    """JAX's persistent compilation cache in the user's cache directory, so that a second
    process (a rerun, the next notebook session) loads the compiled steps instead of
    compiling them again: ``$JSPMHD_CACHE_DIR``, else ``$XDG_CACHE_HOME/jspmhd/xla``, else
    ``~/.cache/jspmhd/xla``. Opt out with ``JSPMHD_COMPILATION_CACHE=0``; a cache directory
    the user configured in JAX is left as it is."""
    if os.environ.get("JSPMHD_COMPILATION_CACHE", "1").lower() in ("0", "off", "no", "false"):
        return
    if jax.config.jax_compilation_cache_dir:
        return
    path = os.environ.get("JSPMHD_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
        "jspmhd", "xla")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:  # read-only home: run without the cache
        return
    jax.config.update("jax_compilation_cache_dir", path)
    # every compiled function, the small ones of a problem setup included
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_enable_compilation_cache()

from ._config import Config  # noqa: E402
from ._diagnostics import diagnostics, diagnostics_from  # noqa: E402
from ._state import Box, Particles, astype  # noqa: E402
from .eos import IdealGas, Isothermal  # noqa: E402
from .equations import Derivatives, check_particles, derivatives, ensure_neighbours  # noqa: E402
from .integrate import Leapfrog, PredictorCorrector  # noqa: E402
from .kernels import CubicSpline, QuinticSpline, WendlandC4  # noqa: E402
from .setup import Headroom, lattice, make_particles  # noqa: E402
from .simulation import SimulationResult, resume, run, simulate  # noqa: E402

__version__ = "0.1.0"

# submodules, imported on first access (``jspmhd.lagrangian.accelerations`` after a bare
# ``import jspmhd``), as numpy and scipy do
_SUBMODULES = (
    "cleaning", "cli", "density", "dissipation", "energy", "eos", "equations", "exact", "gradients",
    "induction", "integrate", "io", "kernels", "lagrangian", "momentum", "neighbours",
    "interop", "plotting", "problems", "render", "setup", "sharding", "simulation", "switches",
    "tensile",
    "tune",
    "validation",
)


def __getattr__(name):
    if name in _SUBMODULES:
        import importlib

        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'jspmhd' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_SUBMODULES))


__all__ = [
    "Box",
    "Config",
    "CubicSpline",
    "Derivatives",
    "Headroom",
    "Leapfrog",
    "PredictorCorrector",
    "SimulationResult",
    "IdealGas",
    "Isothermal",
    "Particles",
    "QuinticSpline",
    "WendlandC4",
    "astype",
    "default_dtype",
    "check_particles",
    "cleaning",
    "density",
    "derivatives",
    "diagnostics",
    "diagnostics_from",
    "dissipation",
    "ensure_neighbours",
    "eos",
    "equations",
    "exact",
    "integrate",
    "io",
    "lagrangian",
    "plotting",
    "render",
    "resume",
    "run",
    "simulate",
    "simulation",
    "kernels",
    "lattice",
    "make_particles",
    "neighbours",
    "problems",
    "switches",
    "tensile",
    "tune",
    "validation",
    "__version__",
]
