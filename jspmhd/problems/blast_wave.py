"""The 2D adiabatic MHD blast wave (paper Fig. 2; Balsara 1998)."""

from __future__ import annotations

import numpy as np

from .._config import Config
from .._state import Box
from ..setup import lattice, make_particles
from ._registry import default_config, register_problem

__all__ = ["blast_wave"]


@register_problem(
    "blast-wave",
    description="2D MHD blast wave, P = 1000 in r < 0.05, Bx = 10/sqrt(4 pi) (paper Fig. 2)",
    t_end=0.02,
    ndim=2,
)
def blast_wave(
    resolution: int = 100,
    *,
    radius: float = 0.05,
    p_in: float = 1000.0,
    p_out: float = 1.0,
    rho0: float = 1.0,
    B0: float = 10.0 / np.sqrt(4.0 * np.pi),
    gamma: float = 1.4,
    smoothing: float = 0.0,
    config: Config | None = None,
    **config_changes,
):
    """Blast wave: rho = 1, P = ``p_in`` for r < ``radius`` and ``p_out`` outside, v = 0,
    B = (B0, 0, 0) with B0 = 10/sqrt(4 pi) (10 G in Gaussian units), gamma = 1.4, on a
    ``resolution``^2 square lattice in the periodic box [-0.5, 0.5]^2; t_end = 0.02.

    Args:
        resolution: particles per side (100).
        radius, p_in, p_out, rho0, B0, gamma: the problem's parameters.
        smoothing: width (in particle spacings) of a tanh smoothing of the pressure jump
            (0: sharp, as in the paper).
        config: base `Config` (default: `MHD_DEFAULTS` on the seed defaults, total energy
            equation);
            **config_changes: passed to ``Config.replace``.

    Returns: (particles, config).
    """
    box = Box([-0.5, -0.5], [0.5, 0.5], periodic=True)
    config = default_config(box, config, gamma=gamma, **config_changes)
    x = lattice(box, resolution)
    n = x.shape[0]
    r = np.sqrt(np.sum(x**2, axis=-1))
    if smoothing > 0:
        w = 0.5 * (1.0 - np.tanh((r - radius) / (smoothing / resolution)))
    else:
        w = (r < radius).astype(float)
    P = p_out + (p_in - p_out) * w
    m = np.full(n, rho0 / n)
    B = np.zeros((n, 3))
    B[:, 0] = B0
    return make_particles(config, x, m, B=B, P=P)
