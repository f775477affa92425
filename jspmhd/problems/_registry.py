"""The problem registry read by the CLI (``jspmhd list``, ``jspmhd run NAME``)."""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable

__all__ = ["ProblemSpec", "PROBLEMS", "register_problem", "get_problem", "MHD_DEFAULTS",
           "default_config"]

#: The scheme the problems run by default where no ``config`` is passed: the Borve
#: correction in place of the paper's R (it cures the tensile instability at every beta; on
#: Brio-Wu, the linear waves, the blast wave and Orszag-Tang it is measured better than
#: eps = 0.8, n = 5, see ``benchmarks/validate.py``) and the shear resistive signal speed.
#: Pass ``config=Config(box=...)`` (or these keys as ``config_changes``) for the paper's.
MHD_DEFAULTS = {"borve_correction": True, "resistivity_signal": "shear", "tensile_eps": 0.0}


def default_config(box, config=None, **changes):
    """``config`` with ``box`` (if given), else ``Config(box, **MHD_DEFAULTS)``; then
    ``changes`` applied (``Config.replace``)."""
    from .._config import Config

    base = Config(box=box, **MHD_DEFAULTS) if config is None else config.replace(box=box)
    return base.replace(**changes) if changes else base


@dataclasses.dataclass(frozen=True)
class ProblemSpec:
    """A named initial-value problem.

    Attributes:
        name: the CLI name (``orszag-tang``).
        setup: ``setup(**parameters) -> (particles, config)``.
        description: one line.
        t_end: default end time.
        ndim: number of dimensions (None if it is a parameter).
        riemann: for 1D Riemann problems, ``riemann(config, **parameters) -> dict`` with
            ``left``, ``right`` (lists rho, P, vx, vy, vz, Bx, By, Bz), ``gamma`` and ``x0``
            (stored in the run file, so that plots overlay `jspmhd.exact.mhd_riemann`), or
            None.
    """

    name: str
    setup: Callable
    description: str
    t_end: float
    ndim: int | None = None
    riemann: Callable | None = None

    def riemann_problem(self, config, **parameters) -> dict | None:
        """The Riemann problem of a run of this problem set up with ``parameters`` (the
        defaults for the others) and ``config`` (its EOS gives gamma), or None."""
        if self.riemann is None:
            return None
        merged = {**self.parameters, **parameters}
        merged.pop("config", None)
        return self.riemann(config, **merged)

    @property
    def parameters(self) -> dict[str, object]:
        """Keyword parameters of ``setup`` with their defaults (the problem's physical and
        resolution parameters: ``--set`` on the command line; not ``headroom``, the
        neighbour list's sizing, an API-only argument)."""
        sig = inspect.signature(self.setup)
        return {
            k: p.default
            for k, p in sig.parameters.items()
            if p.default is not inspect.Parameter.empty and k != "headroom"
        }


PROBLEMS: dict[str, ProblemSpec] = {}


def register_problem(name: str, *, description: str, t_end: float, ndim: int | None = None,
                     riemann: Callable | None = None):
    """Decorator registering ``setup`` as problem ``name`` (see `ProblemSpec`)."""

    def deco(setup):
        PROBLEMS[name] = ProblemSpec(name, setup, description, t_end, ndim, riemann)
        return setup

    return deco


def get_problem(name: str) -> ProblemSpec:
    """The `ProblemSpec` called ``name``; ValueError listing the known names otherwise."""
    key = name.replace("_", "-")
    if key not in PROBLEMS:
        raise ValueError(f"problem: unknown {name!r}; allowed: {', '.join(sorted(PROBLEMS))}")
    return PROBLEMS[key]
