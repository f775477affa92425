"""The Orszag & Tang (1979) vortex (paper Fig. 3)."""

from __future__ import annotations

import numpy as np

from .._config import Config
from .._state import Box
from ..setup import Headroom, lattice, make_particles
from ._registry import default_config, register_problem

__all__ = ["orszag_tang"]

# the flow rarefies to rho = 0.095 and compresses to 0.46 from 0.22 by t = 0.5: h grows by up
# to ~1.5x and the cell occupancies by ~2.1x. Sized for that, the default run compiles one
# step program instead of two (the list re-allocated at step 44 and regridded 41^2 -> 25^2
# cells): 4 s less of a 33 s first run, no slower per step (measured side by side)
HEADROOM = Headroom(h_growth=2.2, occupancy=2.2)
# the defaults, measured at 128^2, t = 0.5 (`benchmarks/validate.py --only cleaning`;
# grid: rho 0.0845 - 0.4956), against the Borve term's work kept in e and no cleaning:
# - the Borve term's work taken from u (total energy conserved to round-off; 6e-16 instead
#   of 1.88e-3, ndspmhd 9e-4);
# - hyperbolic/parabolic cleaning (its parabolic loss is the only energy error: 8.9e-4):
#   mean h|div B|/|B| 0.0117 instead of 0.0292, rho 0.0933 - 0.4628 instead of
#   0.0950 - 0.4581, closest pair 0.181 h instead of 0.187 h, the same steps (520 / 521) and
#   time per step. Without cleaning: 0.0276, 0.0955 - 0.4630, 0.159 h; with cleaning and its
#   loss put into u (cleaning_heating): energy 5e-7, 0.0959 - 0.4620, 0.250 h.
# (The blast wave keeps the work in e: taken from u, its peak along B moves from +0.7% to
# +3.2% of the grid radius. Brio-Wu is the same to four digits either way.)
DEFAULT_CHANGES = {"borve_energy": "conservative", "cleaning": "hyperbolic"}


@register_problem(
    "orszag-tang",
    description="2D Orszag-Tang vortex, periodic unit box (paper Fig. 3)",
    t_end=0.5,
    ndim=2,
)
def orszag_tang(resolution: int = 128, *, config: Config | None = None,
                headroom: Headroom | None = None, **config_changes):
    """Orszag-Tang: rho = 25/(36 pi), P = 5/(12 pi), gamma = 5/3,
    v = (-sin 2 pi y, sin 2 pi x), B = (-sin 2 pi y, sin 4 pi x)/sqrt(4 pi) on a
    ``resolution``^2 lattice in the periodic unit box.

    Args:
        resolution: particles per side (128).
        config: base `Config` (default: `MHD_DEFAULTS` on the seed defaults, gamma = 5/3,
            and ``DEFAULT_CHANGES``: the Borve term's work taken from u, divergence
            cleaning on).
        headroom: the neighbour list's room for the flow (`jspmhd.Headroom`; None:
            ``HEADROOM``, sized for this flow).
        **config_changes: passed to ``Config.replace``.

    Returns: (particles, config).
    """
    box = Box([0.0, 0.0], [1.0, 1.0], periodic=True)
    if config is None:
        config_changes = {**DEFAULT_CHANGES, **config_changes}
    config = default_config(box, config, gamma=5.0 / 3.0, **config_changes)
    x = lattice(box, resolution)
    rho0, p0 = 25.0 / (36.0 * np.pi), 5.0 / (12.0 * np.pi)
    n = x.shape[0]
    m = np.full(n, rho0 / n)
    v = np.stack([-np.sin(2 * np.pi * x[:, 1]), np.sin(2 * np.pi * x[:, 0]), np.zeros(n)], -1)
    B = np.stack(
        [-np.sin(2 * np.pi * x[:, 1]), np.sin(4 * np.pi * x[:, 0]), np.zeros(n)], -1
    ) / np.sqrt(4 * np.pi)
    return make_particles(config, x, m, v=v, B=B, P=p0,
                          headroom=HEADROOM if headroom is None else headroom)
