"""The Ryu & Jones (1995) test 2a: a non-coplanar shock tube with all seven MHD waves."""

from __future__ import annotations

import math

from .._config import Config
from ..switches import Constant, MorrisMonaghan
from ._registry import register_problem
from .brio_wu import BRIO_WU_RESOLUTION
from .shock_tube import riemann_of, shock_tube

__all__ = ["ryu_jones_2a", "RYU_JONES_2A_LEFT", "RYU_JONES_2A_RIGHT", "RYU_JONES_2A_GAMMA"]

_C = 1.0 / math.sqrt(4.0 * math.pi)  # Gaussian B -> mu0 = 1 units
#: (rho, P, vx, vy, vz, Bx, By, Bz), units mu0 = 1 (Ryu & Jones' B / sqrt(4 pi)).
RYU_JONES_2A_LEFT = (1.08, 0.95, 1.2, 0.01, 0.5, 2.0 * _C, 3.6 * _C, 2.0 * _C)
RYU_JONES_2A_RIGHT = (1.0, 1.0, 0.0, 0.0, 0.0, 2.0 * _C, 4.0 * _C, 2.0 * _C)
RYU_JONES_2A_GAMMA = 5.0 / 3.0
RYU_JONES_2A_T_END = 0.2


@register_problem(
    "ryu-jones-2a",
    description="Ryu & Jones (1995) 2a: non-coplanar shock tube, fast/rotational/slow waves "
                "and a contact, gamma = 5/3, t = 0.2",
    t_end=RYU_JONES_2A_T_END,
    ndim=1,
    riemann=lambda config, **_: riemann_of(config, left=RYU_JONES_2A_LEFT,
                                           right=RYU_JONES_2A_RIGHT),
)
def ryu_jones_2a(
    resolution: float = BRIO_WU_RESOLUTION,
    *,
    x_range: tuple[float, float] = (-0.5, 0.5),
    smoothing: float = 0.0,
    boundary_width: float = 6.0,
    config: Config | None = None,
    **config_changes,
):
    """Ryu & Jones 2a: left (rho, P, vx, vy, vz, By, Bz) = (1.08, 0.95, 1.2, 0.01, 0.5,
    3.6/sqrt(4 pi), 2/sqrt(4 pi)), right (1, 1, 0, 0, 0, 4/sqrt(4 pi), 2/sqrt(4 pi)),
    Bx = 2/sqrt(4 pi), gamma = 5/3, jump at x = 0 in [-0.5, 0.5] (Ryu & Jones' [0, 1] shifted),
    t_end = 0.2. The exact solution (`jspmhd.exact.mhd_riemann`) has a fast shock, a
    rotational discontinuity and a slow shock on each side of the contact.

    Equal-mass particles at the Brio-Wu spacing by default (0.0007 in the left, denser
    state: 714 + 666 free particles); the left state flows in at vx = 1.2, so the left
    boundary layer is extended for it (``inflow_time = t_end``, drifting fixed particles, see
    `shock_tube`). Dissipation: the `shock_tube` defaults (``MHD_DEFAULTS`` with
    ``SHOCK_TUBE_RESISTIVITY``: fixed alpha_B = 1, v_sig,B = |v_a - v_b|) with the viscosity
    switch's alpha in [0.1, 2] and a fixed conductivity alpha_u = 1, unless ``config`` or
    ``config_changes`` say otherwise: measured against the exact solution, these brought vx
    from 1.4x ndspmhd's L1 error to below it (the left fast shock's jump of 0.59 in vx is
    most of it), and P, vy, By down too (``benchmarks/bench_resistivity.py``).

    L1 errors over |x| < 0.45 at the default spacing, in ``x_range`` (-1.5, 1.5) (as
    ndspmhd's figures were measured; in (-0.5, 0.5) the boundary layers come within 0.05 of
    that range and every error is ~25% larger): rho 0.0017, P 0.0021, vx 0.00088, vy 0.0019,
    vz 0.0024, By 0.0023, Bz 0.0030 (ndspmhd 0.0039, 0.0059, 0.00095, 0.0029, 0.0026,
    0.0037, 0.0032).

    Args:
        resolution: particles per unit length on the left (1/0.0007).
        x_range, smoothing, boundary_width: see `shock_tube`.
        config: base `Config`; **config_changes: passed to ``Config.replace``.

    Returns: (particles, config).
    """
    if config is None:
        config_changes.setdefault("viscosity", MorrisMonaghan(alpha_min=0.1, alpha_max=2.0))
        config_changes.setdefault("conductivity", Constant(1.0))
    return shock_tube(
        RYU_JONES_2A_LEFT, RYU_JONES_2A_RIGHT, gamma=RYU_JONES_2A_GAMMA, x_range=x_range,
        resolution=resolution, x0=0.0, smoothing=smoothing, boundary_width=boundary_width,
        inflow_time=RYU_JONES_2A_T_END, config=config, **config_changes,
    )
