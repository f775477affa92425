"""One-dimensional MHD Riemann problems (shock tubes) with equal-mass particles.

The two initial states are resolved by equal-mass particles, so the particle spacing follows
the density: ``dx = m / rho`` with ``m = rho_max / resolution``. Beyond each end of
``x_range`` a layer of *fixed* boundary particles (``Particles.fixed``; the integrator does not
evolve them) carries the far state, so that the free particles near the ends see a full kernel
of undisturbed neighbours; the box is then open (non-periodic) and covers those layers.

Inflow: a state with ``vx != 0`` pointing into the domain keeps flowing in when the boundary
layer is long enough to supply it: ``inflow_time`` adds ``|vx| inflow_time`` of extra fixed
particles at that end and sets ``Config.drift_fixed``, so that the fixed particles move with
their own (constant) velocity: the layer moves in as a rigid, undisturbed column and the far
state enters the domain (an outflowing layer moves out likewise; the box is widened for it).
Fixed particles stay fixed once inside ``x_range`` (there is no fixed-to-free conversion), so
the inflow state is exact there only until the first wave reaches them.

Defaults for 1D: the tensile correction is off (``tensile_eps = 0``): in 1D with hfact = 1.2
the paper's R = eps (W_ab/W(dp))^n equals eps for nearest neighbours, so it removes ~80% of the
anisotropic stress between them and the transverse (vy, By) dynamics go wrong (Brio-Wu L1(vy)
0.25 with it, 0.06 without). Without it the conservative force is unstable wherever beta < 1
(the right state of Brio-Wu: a static grid-scale mode with a growth rate ~1.6 N per unit time,
N particles per unit length), so that errors grow with resolution; ``borve_correction = True``
(subtract B (div B) from the force, Borve et al. 2001, as Phantom does) removes that
instability and is the default here (``config_changes`` may override it). Without a
``config`` the resistivity is ``SHOCK_TUBE_RESISTIVITY`` (fixed alpha_B = 1, v_sig,B =
|v_a - v_b|), measured better on every component than the switch with the shear speed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import equinox as eqx
import numpy as np

from .._config import Config
from .._state import Box
from ..setup import Headroom, make_particles
from ..switches import Constant
from ._registry import MHD_DEFAULTS, register_problem

__all__ = [
    "shock_tube",
    "parse_state",
    "STATE_KEYS",
    "jump_profile",
    "lattice_density_factor",
    "SHOCK_TUBE_RESISTIVITY",
]

STATE_KEYS = ("rho", "P", "vx", "vy", "vz", "Bx", "By", "Bz")


#: The artificial resistivity of 1D shock tubes set up without a ``config``: fixed
#: alpha_B = 1 with v_sig,B = |v_a - v_b| (ndspmhd's choice), in place of the Tricco & Price
#: switch and the shear speed of ``MHD_DEFAULTS``. Measured by
#: ``benchmarks/bench_resistivity.py`` at the Brio-Wu spacing: on Ryu & Jones 2a it lowers the
#: L1 error of every component (vy, vz, By, Bz about 2x); on Brio-Wu it is within 2% of
#: alpha_B = 1 with the shear speed (the `brio_wu` setting, kept) and below ndspmhd's figures.
SHOCK_TUBE_RESISTIVITY = {"resistivity": Constant(1.0), "resistivity_signal": "velocity"}

# a tube starts from a jump at rest: in its first step h changes by up to 6% there. With the
# general skin (3%) the list of the default (Sod) run re-allocated in step 1, one compile
# more (whole run 9.9 s)
TUBE_HEADROOM = Headroom(skin=0.06)


def parse_state(state, name: str = "state") -> dict[str, float]:
    """A state as a dict with the keys ``STATE_KEYS`` (missing velocities/fields are 0).

    Args: state, a sequence (rho, P, vx, vy, vz, Bx, By, Bz) (trailing entries may be left out)
    or a mapping with those keys (rho and P required).
    """
    if isinstance(state, Mapping):
        unknown = set(state) - set(STATE_KEYS)
        if unknown:
            raise ValueError(f"{name}: unknown keys {sorted(unknown)}; allowed: {STATE_KEYS}")
        if "rho" not in state or "P" not in state:
            raise ValueError(f"{name}: rho and P are required")
        out = {k: float(state.get(k, 0.0)) for k in STATE_KEYS}
    elif isinstance(state, Sequence | np.ndarray):
        values = [float(s) for s in state]
        if not 2 <= len(values) <= len(STATE_KEYS):
            raise ValueError(f"{name}: expected 2 to 8 values {STATE_KEYS}, got {len(values)}")
        values += [0.0] * (len(STATE_KEYS) - len(values))
        out = dict(zip(STATE_KEYS, values))
    else:
        raise ValueError(f"{name}: expected a sequence or a mapping, got {type(state).__name__}")
    if not (out["rho"] > 0 and out["P"] > 0):
        raise ValueError(f"{name}: rho and P must be positive, got {out['rho']}, {out['P']}")
    return out


def jump_profile(x, x0: float, width: float) -> np.ndarray:
    """Weight of the right state at x: a step at x0 (width 0) or 0.5 (1 + tanh((x - x0)/width))."""
    x = np.asarray(x, dtype=float)
    if width <= 0:
        return (x >= x0).astype(float)
    return 0.5 * (1.0 + np.tanh((x - x0) / width))


@eqx.filter_jit
def _value_on_host(kernel, r, h, ndim):
    """``kernel.value(r, h, ndim)`` as one compiled program (eager jax.numpy would compile
    each operation)."""
    return kernel.value(r, h, ndim)


def lattice_density_factor(kernel, hfact: float, spacing=(1.0,)) -> float:
    """The ratio s = rho_SPH / (m / V_cell) of the self-consistent SPH density of an infinite
    rectangular lattice (cell edges ``spacing``, one per dimension) to its nominal density;
    1 + O(1e-3) for the cubic spline at hfact 1.2 (1.00176 in 1D).

    Solves s = V_cell sum_j W(|r_j|, h) with h = hfact (V_cell / s)^(1/ndim) (the grad-h
    density), so that masses m = rho V_cell / s give a solved density of exactly rho.
    """
    d = np.asarray(spacing, dtype=float).ravel()
    ndim = len(d)
    scale = float(np.prod(d)) ** (1.0 / ndim)
    d = d / scale  # unit cell volume
    s = 1.0
    for _ in range(100):
        h = hfact / s ** (1.0 / ndim)
        reach = [int(np.ceil(kernel.support * h / di)) + 1 for di in d]
        axes = [np.arange(-k, k + 1) * di for k, di in zip(reach, d)]
        grid = np.meshgrid(*axes, indexing="ij")
        r = np.sqrt(sum(g.ravel() ** 2 for g in grid))
        s_new = float(np.sum(np.asarray(_value_on_host(kernel, r, np.asarray(h), ndim))))
        if abs(s_new - s) < 1e-15:
            break
        s = s_new
    return s


def _positions(rhoL, rhoR, m, x0, width, n_left, n_right):
    """Equal-mass positions: cumulative mass from x0 at +-(i + 1/2) m (left and right)."""
    mass_left = (np.arange(n_left) + 0.5) * m
    mass_right = (np.arange(n_right) + 0.5) * m
    if width <= 0:
        return x0 - mass_left / rhoL, x0 + mass_right / rhoR
    # numerical inverse of M(x) = int_x0^x rho(x') dx' on a fine grid (rho is smooth)
    extent_l = mass_left[-1] / min(rhoL, rhoR) + 10 * width if n_left else 0.0
    extent_r = mass_right[-1] / min(rhoL, rhoR) + 10 * width if n_right else 0.0
    dx_fine = min(width, m / max(rhoL, rhoR)) / 20.0
    out = []
    for sign, extent, masses in ((-1.0, extent_l, mass_left), (1.0, extent_r, mass_right)):
        if len(masses) == 0:
            out.append(np.zeros(0))
            continue
        n_fine = int(math.ceil(extent / dx_fine)) + 2
        s = np.linspace(0.0, extent, n_fine)
        xs = x0 + sign * s
        rho = rhoL + (rhoR - rhoL) * jump_profile(xs, x0, width)
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(s))])
        out.append(x0 + sign * np.interp(masses, cum, s))
    return out[0], out[1]


def riemann_of(config, *, left, right, x0=0.0, **_ignored) -> dict | None:
    """The Riemann problem a 1D shock tube sets up (for `ProblemSpec.riemann`): states as
    8-lists, gamma of the config's EOS; None if the EOS is not an ideal gas."""
    gamma = getattr(config.eos, "gamma", None)
    if gamma is None:
        return None
    keys = ("rho", "P", "vx", "vy", "vz", "Bx", "By", "Bz")
    L, R = parse_state(left, "left"), parse_state(right, "right")
    return {"left": [float(L[k]) for k in keys], "right": [float(R[k]) for k in keys],
            "gamma": float(gamma), "x0": float(x0)}


@register_problem(
    "shock-tube",
    description="1D MHD Riemann problem with fixed boundary particles (default: Sod, B = 0)",
    t_end=0.2,
    ndim=1,
    riemann=lambda config, **p: riemann_of(config, **p),
)
def shock_tube(
    left=(1.0, 1.0),
    right=(0.125, 0.1),
    *,
    gamma: float = 1.4,
    x_range: tuple[float, float] = (-0.5, 0.5),
    resolution: float = 400.0,
    x0: float = 0.0,
    smoothing: float = 0.0,
    boundary_width: float = 6.0,
    inflow_time: float = 0.0,
    normalise_mass: bool = True,
    config: Config | None = None,
    headroom: Headroom | None = None,
    **config_changes,
):
    """A 1D MHD Riemann problem with equal-mass particles.

    Args:
        left, right: the states for x < x0 and x > x0: sequences (rho, P, vx, vy, vz, Bx, By,
            Bz) (trailing zeros may be left out) or mappings with those keys. Bx must agree.
        gamma: adiabatic index.
        x_range: the domain of free (evolved) particles.
        resolution: particles per unit length in the denser state (the spacing there is
            1/resolution; in the other state it is larger by the density ratio).
        x0: the position of the jump.
        smoothing: width of a tanh smoothing of the jump in units of the denser spacing
            (0: a sharp jump); every variable follows the same profile and the particles are
            placed so that their spacing follows the smoothed density.
        boundary_width: depth of each fixed boundary layer in smoothing lengths of its state
            (6: the free particles and the fixed ones that they see have full kernels).
        inflow_time: extra boundary layer, |vx| * inflow_time deep, at an end where the state
            flows into the domain, and fixed particles that drift (see the module docstring).
        normalise_mass: scale the (equal) particle mass by 1/`lattice_density_factor` so that
            the solved SPH density of the undisturbed states equals rho (otherwise it is
            higher by 0.18% for the cubic spline at hfact 1.2); the spacing is unchanged.
        config: base `Config` (default: ``MHD_DEFAULTS`` with the resistivity
            ``SHOCK_TUBE_RESISTIVITY``, fixed alpha_B = 1 and v_sig,B = |v_a - v_b|); its box is
            replaced.
        headroom: the neighbour list's room for the flow (`jspmhd.Headroom`; None:
            ``TUBE_HEADROOM``).
        **config_changes: passed to ``Config.replace`` (e.g. ``energy_variable="thermal"``).

    Returns: (particles, config); ``particles.fixed`` marks the boundary layers.
    """
    L, R = parse_state(left, "left"), parse_state(right, "right")
    if not math.isclose(L["Bx"], R["Bx"], rel_tol=1e-12, abs_tol=1e-14):
        raise ValueError(f"Bx: must be equal on both sides in 1D (div B = 0), got "
                         f"{L['Bx']} and {R['Bx']}")
    xa, xb = map(float, x_range)
    if not xa < x0 < xb:
        raise ValueError(f"x0: must lie inside x_range {x_range}, got {x0}")
    if resolution <= 0:
        raise ValueError(f"resolution: must be > 0, got {resolution}")
    if smoothing < 0 or boundary_width < 0 or inflow_time < 0:
        raise ValueError("smoothing, boundary_width and inflow_time must be >= 0")

    if config is None:
        base = Config(box=Box([xa], [xb], periodic=False),
                      **(MHD_DEFAULTS | SHOCK_TUBE_RESISTIVITY))
    else:
        base = config
    probe = base.replace(**config_changes) if config_changes else base
    hfact = float(probe.hfact)

    rho_max = max(L["rho"], R["rho"])
    m = rho_max / float(resolution)
    dxL, dxR = m / L["rho"], m / R["rho"]
    width = smoothing * m / rho_max
    depth_l = boundary_width * hfact * dxL + max(L["vx"], 0.0) * inflow_time
    depth_r = boundary_width * hfact * dxR + max(-R["vx"], 0.0) * inflow_time
    # enough particles on each side to reach past the boundary layer (sharp-jump count plus
    # a margin for the smoothing); the surplus is trimmed below
    n_left = int(math.ceil((x0 - xa + depth_l) / dxL + 2 * smoothing * rho_max / L["rho"])) + 2
    n_right = int(math.ceil((xb - x0 + depth_r) / dxR + 2 * smoothing * rho_max / R["rho"])) + 2
    x_left, x_right = _positions(L["rho"], R["rho"], m, x0, width, n_left, n_right)
    x_left = x_left[x_left > xa - depth_l][::-1]
    x_right = x_right[x_right < xb + depth_r]
    x = np.concatenate([x_left, x_right])
    fixed = (x < xa) | (x > xb)

    drifting = inflow_time > 0 and (L["vx"] != 0.0 or R["vx"] != 0.0)
    out_l = max(-L["vx"], 0.0) * inflow_time if drifting else 0.0  # outflowing layers move
    out_r = max(R["vx"], 0.0) * inflow_time if drifting else 0.0   # out: room for them
    box = Box([x[0] - 0.5 * dxL - out_l], [x[-1] + 0.5 * dxR + out_r], periodic=False)
    extra = {"borve_correction": True}
    if drifting:
        extra["drift_fixed"] = True
    extra = {k: v for k, v in extra.items() if k not in config_changes}
    config = base.replace(box=box, gamma=gamma, **extra, **config_changes)

    w = jump_profile(x, x0, width)
    q = {k: L[k] + (R[k] - L[k]) * w for k in STATE_KEYS}
    v = np.stack([q["vx"], q["vy"], q["vz"]], axis=-1)
    B = np.stack([np.full_like(x, L["Bx"]), q["By"], q["Bz"]], axis=-1)
    h0 = hfact * m / q["rho"]
    if normalise_mass:
        factor = lattice_density_factor(probe.kernel, hfact)
        m, h0 = m / factor, h0 / factor
    return make_particles(config, x[:, None], m, v=v, B=B, P=q["P"], h=h0, fixed=fixed,
                          headroom=TUBE_HEADROOM if headroom is None else headroom)
