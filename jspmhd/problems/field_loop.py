"""Advection of a weak magnetic field loop (Gardiner & Stone 2005)."""

from __future__ import annotations

import numpy as np

from .._config import Config
from .._state import Box
from ..setup import lattice, make_particles
from ._registry import default_config, register_problem

__all__ = ["field_loop", "field_loop_B"]


def field_loop_B(x, *, amplitude: float = 1e-3, radius: float = 0.3, center=(0.0, 0.0),
                 box_size=None) -> np.ndarray:
    """B = curl(A_z z) for A_z = A0 (R - r) (r < R), 0 outside: B = A0 (-y, x)/r inside.

    Args: x (N, 2) positions; amplitude A0; radius R; center; box_size (Lx, Ly) for the
    minimum image on a periodic box (None: plain distances). Returns (N, 3).
    """
    d = np.asarray(x, dtype=float) - np.asarray(center, dtype=float)
    if box_size is not None:
        L = np.asarray(box_size, dtype=float)
        d = d - L * np.round(d / L)
    r = np.sqrt(np.sum(d**2, axis=-1))
    inside = (r < radius) & (r > 0)
    rs = np.where(inside, r, 1.0)
    B = np.zeros((len(d), 3))
    B[:, 0] = np.where(inside, -amplitude * d[:, 1] / rs, 0.0)
    B[:, 1] = np.where(inside, amplitude * d[:, 0] / rs, 0.0)
    return B


@register_problem(
    "field-loop",
    description="2D advection of a weak field loop, A_z = A0 (R - r), v = (2, 1) "
    "(Gardiner & Stone 2005)",
    t_end=2.0,
    ndim=2,
)
def field_loop(
    resolution: int = 64,
    *,
    amplitude: float = 1e-3,
    radius: float = 0.3,
    velocity: tuple[float, float] = (2.0, 1.0),
    vz: float = 0.0,
    rho0: float = 1.0,
    P0: float = 1.0,
    gamma: float = 5.0 / 3.0,
    unit_box: bool = False,
    config: Config | None = None,
    **config_changes,
):
    """Field-loop advection: rho = 1, P = 1, v = (2, 1, vz), B = curl(A_z z) with
    A_z = A0 (R - r) for r < R = 0.3, A0 = 1e-3, in the periodic box [-1, 1] x [-0.5, 0.5]
    (``unit_box``: [-0.5, 0.5]^2); the loop crosses the box once per unit time (t_end = 2:
    two crossings). Plasma beta = 2 P / A0^2 = 2e6.

    Args:
        resolution: particles per unit length (64: a 128 x 64 lattice, Gardiner & Stone's
            grid).
        amplitude, radius, velocity, vz, rho0, P0, gamma: the problem's parameters.
        unit_box: use [-0.5, 0.5]^2 (the loop then returns at t = 1 for v = (1, 1) and at
            t = 1 along x for v = (2, 1)).
        config: base `Config` (default: `MHD_DEFAULTS` on the seed defaults);
            **config_changes: passed to ``Config.replace``.

    Returns: (particles, config).
    """
    if unit_box:
        box = Box([-0.5, -0.5], [0.5, 0.5], periodic=True)
        n_axes = (resolution, resolution)
    else:
        box = Box([-1.0, -0.5], [1.0, 0.5], periodic=True)
        n_axes = (2 * resolution, resolution)
    config = default_config(box, config, gamma=gamma, **config_changes)
    x = lattice(box, n_axes)
    n = x.shape[0]
    m = np.full(n, rho0 * float(box.volume) / n)
    v = np.zeros((n, 3))
    v[:, 0], v[:, 1], v[:, 2] = velocity[0], velocity[1], vz
    B = field_loop_B(x, amplitude=amplitude, radius=radius, box_size=np.asarray(box.size))
    return make_particles(config, x, m, v=v, B=B, P=P0)
