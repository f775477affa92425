"""The Brio & Wu (1988) shock tube (paper Fig. 1)."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from .._config import Config
from .._host import to_device
from .._state import Box
from ..switches import Constant, MorrisMonaghan
from ._registry import register_problem
from .shock_tube import riemann_of, shock_tube

__all__ = ["brio_wu", "BRIO_WU_LEFT", "BRIO_WU_RIGHT", "BRIO_WU_GAMMA", "BRIO_WU_RESOLUTION"]

#: (rho, P, vx, vy, vz, Bx, By, Bz), units mu0 = 1.
BRIO_WU_LEFT = (1.0, 1.0, 0.0, 0.0, 0.0, 0.75, 1.0, 0.0)
BRIO_WU_RIGHT = (0.125, 0.1, 0.0, 0.0, 0.0, 0.75, -1.0, 0.0)
BRIO_WU_GAMMA = 2.0
#: the paper's (and ndspmhd's) left spacing 0.0007
BRIO_WU_RESOLUTION = 1.0 / 0.0007


@register_problem(
    "brio-wu",
    description="Brio & Wu (1988) MHD shock tube, gamma = 2, Bx = 0.75 (paper Fig. 1)",
    t_end=0.1,
    ndim=1,
    riemann=lambda config, **_: riemann_of(config, left=BRIO_WU_LEFT, right=BRIO_WU_RIGHT),
)
def brio_wu(
    resolution: float = BRIO_WU_RESOLUTION,
    *,
    x_range: tuple[float, float] = (-0.5, 0.5),
    smoothing: float = 0.0,
    boundary_width: float = 6.0,
    config: Config | None = None,
    **config_changes,
):
    """Brio-Wu: left (rho, P, vx, vy, By) = (1, 1, 0, 0, 1), right (0.125, 0.1, 0, 0, -1),
    Bx = 0.75, gamma = 2, jump at x = 0, x in [-0.5, 0.5], t_end = 0.1.

    Equal-mass particles, left spacing 1/resolution (0.0007 by default: 714 + 89 free
    particles) and eight times that on the right, with fixed boundary layers beyond +-0.5.
    Dissipation as in ndspmhd's Brio-Wu input (mshk1.in): viscosity switch with
    alpha in [0.1, 2] (ndspmhd's iavlim=2 lets alpha reach 2), fixed alpha_B = 1 and
    alpha_u = 1 (no switches); tensile correction off (see `shock_tube`); total energy
    equation; ``borve_correction = True`` (see `shock_tube`) and ``resistivity_signal =
    "shear"`` (resistive signal speed |v_ab x r_hat| as in Phantom; ndspmhd uses the fast
    speed). All of it can be changed through
    ``config``/``**config_changes``.

    Args:
        resolution: particles per unit length on the left (1/0.0007).
        x_range, smoothing, boundary_width: see `shock_tube`.
        config: base `Config`; **config_changes: passed to ``Config.replace``.

    Returns: (particles, config).
    """
    if config is None:
        config = Config(
            box=Box([-0.5], [0.5], periodic=False), tensile_eps=0.0,
            viscosity=MorrisMonaghan(alpha_min=0.1, alpha_max=2.0),
            resistivity=Constant(1.0), conductivity=Constant(1.0), resistivity_signal="shear",
        )
    particles, config = shock_tube(
        BRIO_WU_LEFT, BRIO_WU_RIGHT, gamma=BRIO_WU_GAMMA, x_range=x_range,
        resolution=resolution, x0=0.0, smoothing=smoothing, boundary_width=boundary_width,
        config=config, **config_changes,
    )
    return _start_conductivity_at_minimum(particles, config), config


def _start_conductivity_at_minimum(particles, config):
    """alpha_u = alpha_min at t = 0 (ndspmhd starts the conductivity switch from 0)."""
    a = to_device(np.full(particles.alpha_u.shape, float(config.conductivity.alpha_min),
                          np.asarray(particles.alpha_u).dtype))
    return eqx.tree_at(lambda p: p.alpha_u, particles, a)
