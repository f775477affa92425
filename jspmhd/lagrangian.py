"""The discrete Lagrangian of SPMHD and the equations of motion from ``jax.grad``.

    L = sum_a m_a [ v_a^2/2 - u_a(rho_a, s_a) - B_a^2/(2 rho_a) ]              (mu0 = 1)

with rho_a from the density summation (12) and h_a tied to rho_a (grad-h: the h solve is
differentiated implicitly), the entropy s_a held fixed, and the magnetic constraint: for a
virtual displacement xi (N, 3) the positions move by the first ndim components of xi and
B/rho moves as the discrete induction equation (17) says, with v replaced by xi,

    delta(B/rho)_a = -(1/(Omega_a rho_a^2)) sum_b m_b xi_ab (B_a . grad_a W_ab(h_a)),

linear in xi with its coefficients taken at the undisplaced state. With E(xi) the internal
plus magnetic energy of the displaced, constrained configuration,

    dv_a/dt = -(1/m_a) dE/dxi_a at xi = 0.

All three components of xi change B/rho, which gives the transverse forces of 1D problems.
This module turns "SPMHD follows from a variational principle" (Price & Monaghan 2004b) into
an executable check of `jspmhd.derivatives`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._checks import OVERFLOW, checked
from ._config import Config
from ._pairs import as_columns, dot, gather_vector
from ._state import Particles
from .cleaning import cleaning_dissipation, cleaning_energy
from .density import density_on_list, unconverged
from .equations import (
    _UNCONVERGED,
    _derivatives,
    ensure_neighbours,
    internal_energy,
    solve_state_density,
)
from .neighbours import build

__all__ = [
    "Action",
    "action",
    "constrained_energy",
    "potential_energy",
    "accelerations",
    "rates",
    "conservation_report",
    "total_energy_rate",
]


class Action(eqx.Module):
    """The undisplaced state the constrained energy is expanded about.

    Attributes: particles; config; idx (N, K) neighbour list (fixed during the variation);
    rho0, h0, omega0, u0 (N,); gradW0 (N, K, ndim) = grad_a W_ab(h_a) at xi = 0;
    m_b (N, K) neighbour masses (zero for padding).
    """

    particles: Particles
    config: Config
    idx: Array
    rho0: Array
    h0: Array
    omega0: Array
    u0: Array
    gradW0: Array
    m_b: Array


def action(particles: Particles, config: Config) -> Action:
    """Prepare the constrained action of a state (solves h and rho once). jit-able.

    A truncated neighbour list or an h solve that does not converge is an error
    (``config.checks="raise"``, the default: the compiled program raises it); with
    ``"off"`` the results are not checked."""
    nlist = build(config.neighbours, particles.x, particles.h, config.box)
    nlist, pairs, m_b, dens = solve_state_density(particles, config, nlist)
    rho0 = checked(dens.rho, config, [
        (nlist.overflow, OVERFLOW),
        (unconverged(config, dens.info, nlist.overflow), _UNCONVERGED),
    ], where="lagrangian")
    F = config.kernel.gradient(pairs.r, dens.h[:, None], particles.ndim)
    return Action(
        particles=particles, config=config, idx=nlist.dense(), rho0=rho0, h0=dens.h,
        omega0=dens.omega, u0=internal_energy(particles, dens.rho),
        gradW0=F[None] * pairs.rhat, m_b=m_b,
    )


def _density_at(act: Action, x: Array) -> Array:
    """Density sum (12) with h solved (implicitly differentiable) at positions x, (N,)."""
    return density_on_list(x, act.particles.m, act.idx, act.h0, act.config)[2].rho


def _constraint(act: Action, xi: Array) -> Array:
    """delta(B/rho) of (17) with v -> xi, coefficients at xi = 0, (N, 3)."""
    p = act.particles
    B0 = as_columns(p.Brho * act.rho0[:, None])
    bdotgrad = dot(B0, act.gradW0, p.ndim)
    xi_ab = as_columns(xi) - gather_vector(xi, act.idx)
    coef = 1.0 / (act.omega0 * act.rho0**2)
    return (-coef[None] * jnp.sum((act.m_b * bdotgrad)[None] * xi_ab, axis=-1)).T


def _displaced(act: Action, xi: Array):
    """(rho (N,), B/rho (N, 3)) of the configuration displaced by xi (N, 3)."""
    p = act.particles
    return _density_at(act, p.x + xi[:, : p.ndim]), p.Brho + _constraint(act, xi)


def potential_energy(act: Action, x: Array, Brho: Array) -> Array:
    """sum_a m_a [u_a(rho_a(x)) + rho_a(x) |B/rho|_a^2 / 2] at fixed entropy (scalar)."""
    rho = _density_at(act, x)
    u = act.config.eos.adiabatic_internal_energy(rho, act.rho0, act.u0)
    return jnp.sum(act.particles.m * (u + 0.5 * rho * jnp.sum(Brho**2, axis=-1)))


def constrained_energy(act: Action, xi: Array) -> Array:
    """E(xi): internal plus magnetic energy of the displaced, constrained state (scalar)."""
    p = act.particles
    return potential_energy(act, p.x + xi[:, : p.ndim], p.Brho + _constraint(act, xi))


@eqx.filter_jit
def accelerations(particles: Particles, config: Config) -> Array:
    """dv/dt = -(1/m) dE/dxi at xi = 0, by ``jax.grad``, (N, 3)."""
    act = action(particles, config)
    xi0 = jnp.zeros((particles.n, 3), particles.x.dtype)
    return -jax.grad(lambda xi: constrained_energy(act, xi))(xi0) / particles.m[:, None]


@eqx.filter_jit
def rates(particles: Particles, config: Config) -> dict[str, Array]:
    """The adiabatic rates that follow from the same action.

    Returns a dict: ``dvdt`` (N, 3); ``drhodt``, ``dudt`` and ``dedt`` (N,), the last being
    v.dv/dt + du/dt + d(B^2/2 rho)/dt with the derivatives along xi = v (jax.jvp);
    ``dBrhodt`` (N, 3) (the constraint along v, i.e. eq. 17).
    """
    act = action(particles, config)
    xi0 = jnp.zeros((particles.n, 3), particles.x.dtype)
    dvdt = -jax.grad(lambda xi: constrained_energy(act, xi))(xi0) / particles.m[:, None]
    v = particles.v

    def internal(xi):
        rho, Brho = _displaced(act, xi)
        u = config.eos.adiabatic_internal_energy(rho, act.rho0, act.u0)
        return rho, Brho, u, u + 0.5 * rho * jnp.sum(Brho**2, axis=-1)

    _, (drhodt, dBrhodt, dudt, dint) = jax.jvp(internal, (xi0,), (v,))
    dedt = jnp.sum(v * dvdt, axis=-1) + dint
    return {"dvdt": dvdt, "drhodt": drhodt, "dudt": dudt, "dedt": dedt, "dBrhodt": dBrhodt}


def _state_energy(particles: Particles, config: Config, idx, x, v, Brho, energy, psi):
    """Total energy sum m (v^2/2 + u + B^2/2rho) plus the cleaning energy
    sum m psi^2/(2 rho) (psi = psi/c_h, `jspmhd.cleaning`) as a function of the evolved
    variables."""
    p = eqx.tree_at(lambda q: (q.x, q.v, q.Brho, q.energy), particles, (x, v, Brho, energy))
    dens = density_on_list(x, p.m, idx, particles.h, config)[2]
    u = internal_energy(p, dens.rho)
    per = 0.5 * jnp.sum(v**2, -1) + u + 0.5 * dens.rho * jnp.sum(Brho**2, -1)
    return jnp.sum(p.m * per) + cleaning_energy(p.m, dens.rho, psi)


def _relative(a, b):
    scale = jnp.max(jnp.abs(b))
    return jnp.max(jnp.abs(a - b)) / jnp.where(scale > 0, scale, 1.0)


def _energy_rates(particles: Particles, config: Config, full) -> dict[str, Array]:
    """d(E + E_psi)/dt by jax.jvp along the hand-coded rates ``full`` (a `Derivatives`), the
    parabolic cleaning dissipation, both relative to ``scale`` (also returned)."""
    out_ = {}
    idx = full.neighbours.dense()
    _, de_total = jax.jvp(
        lambda x, v, brho, en, psi: _state_energy(particles, config, idx, x, v, brho, en, psi),
        (particles.x, particles.v, particles.Brho, particles.energy, particles.psi),
        (particles.v[:, : particles.ndim], full.dvdt, full.dBrhodt, full.denergydt,
         full.dpsidt),
    )
    m = particles.m
    escale = jnp.sum(m * jnp.abs(full.dudt)) + jnp.sum(
        m * jnp.abs(jnp.sum(particles.v * full.dvdt, -1)))
    if config.cleaning != "none":  # the magnetic-energy exchange of the cleaning term
        B = particles.Brho * full.rho[:, None]
        escale = escale + jnp.sum(m * jnp.abs(jnp.sum(B * full.dBrhodt, -1))) + jnp.sum(
            m * jnp.abs(particles.psi * full.dpsidt) / full.rho)
        out_["cleaning_decay"] = cleaning_dissipation(m, full.rho, particles.psi,
                                                     full.dpsidt_decay) / escale
    else:
        out_["cleaning_decay"] = jnp.zeros((), escale.dtype)
    out_["total_energy_rate"] = de_total / escale
    return {**out_, "scale": escale}


@eqx.filter_jit
def total_energy_rate(particles: Particles, config: Config) -> dict[str, Array]:
    """d(E + E_psi)/dt of the hand-coded rates by jax.jvp (E = sum m (v^2/2 + u + B^2/2rho),
    E_psi = sum m (psi/c_h)^2/(2 rho), `jspmhd.cleaning`), every term of ``config`` on.

    Returns a dict of scalars: ``total_energy_rate`` and ``cleaning_decay`` (the parabolic
    dissipation, `jspmhd.cleaning.cleaning_dissipation`), both relative to ``scale`` =
    sum m (|du/dt| + |v.dv/dt|) (+ sum m |B.d(B/rho)/dt| + sum m |psi dpsi/dt| / rho with
    cleaning on). ``config.neighbours`` must be set.
    """
    return _energy_rates(particles, config, _derivatives(particles, config))


@eqx.filter_jit
def _report_arrays(particles: Particles, config: Config) -> dict[str, Array]:
    """Every figure of `conservation_report` as arrays, in one compiled call."""
    ideal = config.ideal()
    hand = _derivatives(particles, ideal)
    auto = rates(particles, ideal)
    key = "dedt" if particles.energy_variable == "total" else "dudt"
    out = {
        "force_vs_autodiff": _relative(hand.dvdt, auto["dvdt"]),
        "energy_rate_vs_autodiff": _relative(hand.denergydt, auto[key]),
    }
    act = action(particles, ideal)
    xi0 = jnp.zeros((particles.n, 3), particles.x.dtype)
    energy = lambda xi: constrained_energy(act, xi)  # noqa: E731
    scale = jnp.sum(jnp.abs(jax.grad(energy)(xi0)))
    trans = 0.0
    for axis in range(particles.ndim):
        e = jnp.zeros_like(xi0).at[:, axis].set(1.0)
        trans = trans + jnp.abs(jax.jvp(energy, (xi0,), (e,))[1])
    out["translation_invariance"] = trans / scale
    out["rotation_invariance"] = jnp.asarray(jnp.nan)
    if particles.ndim == 3 and not any(config.box.periodic):
        omega = jnp.array([0.3, -0.5, 0.8])

        def rotated(s):  # positions and B/rho rotated together (v does not enter E)
            rot = lambda q: q + s * jnp.cross(omega, q)  # noqa: E731
            return potential_energy(act, rot(particles.x), rot(particles.Brho))

        out["rotation_invariance"] = jnp.abs(jax.jvp(rotated, (0.0,), (1.0,))[1]) / scale
    full = _derivatives(particles, config)
    out.update(_energy_rates(particles, config, full))
    m = particles.m
    escale = out.pop("scale")
    out["tensile_work"] = jnp.sum(m * jnp.sum(particles.v * full.dvdt_tensile, -1)) / escale
    out["momentum_rate"] = jnp.max(jnp.abs(jnp.sum(m[:, None] * full.dvdt, 0))) / jnp.sum(
        m[:, None] * jnp.abs(full.dvdt))
    out["min_heating"] = jnp.min(full.dudt_heating)
    return out


def conservation_report(particles: Particles, config: Config) -> dict[str, float]:
    """Autodiff checks of the hand-coded equations, as a dict of floats (notebook-friendly).

    Keys:
        force_vs_autodiff: max |a_hand - a_grad| / max |a_grad| (dissipation and tensile off).
        energy_rate_vs_autodiff: same for the per-particle energy rate (de/dt or du/dt).
        translation_invariance: |d/ds E(xi = s e)| summed over axes, relative to sum |dE/dxi|
            (Noether: sum of forces = 0).
        rotation_invariance: the change of E under an infinitesimal rotation of x and B
            together (3D, open boxes only; NaN otherwise), relative; v enters only the
            kinetic energy, which is rotation invariant by itself.
        total_energy_rate: d E_total/dt as a jax.jvp along the full hand-coded rates, relative
            to sum m (|du/dt| + |v.dv/dt|) (0 up to the tensile work, see next).
        tensile_work: sum m v . (dv/dt)_R, relative like the previous.
        cleaning_decay: the parabolic cleaning dissipation sum m psi (dpsi/dt)_decay / rho
            (<= 0; 0 without cleaning), relative like the previous. With cleaning on,
            total_energy_rate includes the cleaning energy and the scale includes
            sum m |B . d(B/rho)/dt| and |m psi (dpsi/dt) / rho|.
        momentum_rate: |sum m dv/dt| / sum m |dv/dt| with every term on.
        min_heating: the smallest viscous + resistive heating rate (>= 0).
    """
    if config.neighbours is None:
        config = ensure_neighbours(particles, config)
    return {k: float(v) for k, v in _report_arrays(particles, config).items()}
