"""The hand-coded SPMHD right-hand side: `derivatives(particles, config)`.

One evaluation: neighbour list (cell list, rebuilt inside), h and rho by Newton-Raphson
(the list overflows if h outgrows its skin), the SPH gradient estimates for the switches,
then the momentum (13), induction (17), energy (16 or thermal) equations, the tensile
correction (14-15), the dissipation terms and the switch rates. The formulas live in
`momentum`, `induction`, `energy`, `tensile`, `dissipation`, `gradients` and `switches`.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from . import _pairs as _blocks
from . import neighbours as _nb
from ._checks import OVERFLOW, checked, is_concrete
from ._config import Config
from ._halo import LOCAL, SlabRows
from ._pairs import Pairs, as_columns, dot, gather, gather_vector, safe_sqrt
from ._state import Particles
from .cleaning import cleaning_induction, cleaning_speed, psi_rate
from .density import DensityResult, density_on_list, density_on_rows, unconverged
from .dissipation import dissipation_rates, fast_speed_along
from .energy import thermal_energy_rate, total_energy_rate
from .gradients import Gradients, gradient_estimates
from .induction import density_rate, induction_rate
from .momentum import (
    divergence_B_symmetric,
    momentum_rate,
    stress_projections,
    tensile_acceleration,
)
from .switches import SwitchInputs
from .tensile import tensile_factor_or_zero

__all__ = ["Derivatives", "derivatives", "internal_energy", "check_particles", "ensure_neighbours"]


class Derivatives(eqx.Module):
    """Rates and the state quantities they were computed with.

    Attributes:
        dvdt: acceleration (N, 3), every term included.
        dBrhodt: d(B/rho)/dt (N, 3).
        denergydt: rate of ``particles.energy`` (N,): de/dt or du/dt.
        dudt: thermal-energy rate (N,) (adiabatic + dissipative + tensile heating if any).
        drhodt: continuity-equation rate of the density sum (N,).
        dalphadt, dalphaBdt, dalphaudt: switch rates (N,).
        dpsidt: rate of the cleaning field psi/c_h (N,) (zeros with ``cleaning="none"``).
        dpsidt_decay: its parabolic part -sigma c_h (psi/c_h) / h (N,).
        cleaning_speed: c_h (N,) (zeros with ``cleaning="none"``).
        dvdt_tensile: the tensile-correction part of dvdt (N, 3).
        dudt_dissipation: heating + conduction part of dudt (N,).
        dudt_heating: viscous + resistive heating (N,), >= 0 particle by particle.
        h, rho, omega, pressure, sound_speed, u: solved state (N,).
        alpha, alpha_B, alpha_u: switch values used in the dissipation terms (N,).
        gradients: `jspmhd.gradients.Gradients` (div v, div B, grad B, ...).
        dt: largest stable time step (scalar) over the non-fixed particles.
        neighbours: the `NeighbourList` used.
        overflow: scalar bool; True means the neighbour list was truncated (results invalid).
        density_info: (iterations, bound on the relative error of h left, at-upper flag) of
            the h solve (`jspmhd.density.solve_smoothing_length`).
    """

    dvdt: Array
    dBrhodt: Array
    denergydt: Array
    dudt: Array
    drhodt: Array
    dalphadt: Array
    dalphaBdt: Array
    dalphaudt: Array
    dpsidt: Array
    dpsidt_decay: Array
    cleaning_speed: Array
    dvdt_tensile: Array
    dudt_dissipation: Array
    dudt_heating: Array
    h: Array
    rho: Array
    omega: Array
    pressure: Array
    sound_speed: Array
    u: Array
    alpha: Array
    alpha_B: Array
    alpha_u: Array
    gradients: Gradients
    dt: Array
    neighbours: _nb.NeighbourList
    overflow: Array
    density_info: Array


def internal_energy(particles: Particles, rho: Array) -> Array:
    """u from the evolved energy variable at density rho, (N,)."""
    if particles.energy_variable == "thermal":
        return particles.energy
    return (
        particles.energy
        - 0.5 * jnp.sum(particles.v**2, axis=-1)
        - 0.5 * rho * jnp.sum(particles.Brho**2, axis=-1)
    )


def _flag_outgrown_list(particles, nlist, dens, rows=LOCAL):
    """The list ``nlist`` (built for ``particles.h``) marked ``overflow`` if the h solve
    ``dens`` stopped at the upper bound of its skin, with ``max_h_growth`` the largest
    relative growth of h beyond the h the list was built for. The step is then not taken and
    the host re-allocates a wider skin (`jspmhd.simulation`); a rebuild inside the
    evaluation would cover this too, but it doubles the density solve's compiled code for a
    case that the 3% skin makes rare (measured growths: <= 1.9% in the standard runs).
    ``rows``: the own rows (`jspmhd._halo`; the growth is over them, this device's)."""
    growth = jnp.max(rows.own(jax.lax.stop_gradient(dens.h) / particles.h)) - 1.0
    return eqx.tree_at(lambda n: (n.overflow, n.max_h_growth), nlist,
                       (nlist.overflow | (dens.info[2] > 0),
                        growth.astype(nlist.max_h_growth.dtype)))


def solve_state_density(
    particles, config, nlist
) -> tuple[_nb.NeighbourList, Pairs, Array, DensityResult]:
    """Neighbour list, pair geometry, neighbour masses and the h/rho solve of a state on the
    dense list (`NeighbourList.dense`, the layout of the Lagrangian); the list is marked
    ``overflow`` if h outgrows its skin."""
    pairs, m_b, dens = density_on_list(particles.x, particles.m, nlist.dense(), particles.h,
                                       config)
    return _flag_outgrown_list(particles, nlist, dens), pairs, m_b, dens


_UNCONVERGED = ("density: the smoothing-length iteration did not converge (h = hfact "
                "(m/rho)^(1/ndim) has no solution within the iteration limit; check masses and "
                "positions)")


def _solved_state(particles: Particles, config: Config, rows=LOCAL) -> dict:
    """Stage 1 of an evaluation: neighbour list, h and rho (with the convergence check), and
    the per-particle quantities the pair passes use (a dict of (N,) / (N, 3) arrays, plus
    ``nlist`` and ``density``). ``rows``: the rows this device owns (`jspmhd._halo`); the
    halo rows of h, rho and Omega are then their owners' (the check is the caller's)."""
    # (on a device of a slab decomposition: a grid over its own stretch of axis 0)
    cap, x_grid, grid_box, excess = rows.local_grid(config.neighbours, particles.x,
                                                     config.box)
    nlist = _nb.build(cap, x_grid, particles.h, grid_box)
    if rows.sharded:  # rows beyond that grid: reported as a halo shortfall (re-sort)
        nlist = eqx.tree_at(lambda n: n.max_halo_shortfall, nlist,
                            excess.astype(nlist.max_halo_shortfall.dtype))
    dens = density_on_rows(particles.x, particles.m, nlist, particles.h, config, own=rows)
    nlist = _flag_outgrown_list(particles, nlist, dens, rows)
    if rows.sharded:  # the halo rows' h, rho, Omega from their owners (full neighbourhoods)
        solved = rows.refresh(jnp.stack([dens.h, dens.rho, dens.omega], axis=-1))
        dens = dataclasses.replace(dens, h=solved[:, 0], rho=solved[:, 1],
                                   omega=solved[:, 2])
    h = dens.h
    if config.checks == "raise" and not rows.sharded:
        h = eqx.error_if(
            h,
            unconverged(config, dens.info, nlist.overflow),
            _UNCONVERGED,
        )
    rho, omega = dens.rho, dens.omega
    B = particles.Brho * rho[:, None]
    u = internal_energy(particles, rho)
    return dict(nlist=nlist, density=dens, h=h, rho=rho, omega=omega, v=particles.v, B=B, u=u,
                P=config.eos.pressure(rho, u), c=config.eos.sound_speed(rho, u),
                inv_h=1.0 / h, inv_omega=1.0 / omega, coef=1.0 / (omega * rho**2))


def _n_blocks(particles: Particles, st: dict, config: Config) -> int:
    return _blocks.block_count(particles.n, st["nlist"].idx.shape[1], config.block_size,
                               particles.x.dtype.itemsize)


def _uses_acceleration(config: Config) -> bool:
    return any(getattr(s, "uses_acceleration", False)
               for s in (config.viscosity, config.resistivity, config.conductivity))


def _used_acceleration(config: Config, acceleration):
    """``acceleration`` as an array where a switch of ``config`` uses it, else None (so that
    the other programs are traced and cached without it)."""
    if acceleration is None or not _uses_acceleration(config):
        return None
    return jnp.asarray(acceleration)


def _gradient_pass(particles: Particles, config: Config, st: dict, acceleration=None,
                   rows=LOCAL):
    """Stage 2: the SPH gradient estimates (pair pass) and the switches. ``acceleration``
    (N, 3): the previous step's, for a switch that uses d(div v)/dt (None: zero).
    ``rows``: the own rows (`jspmhd._halo`); the halo rows of the switch values are then
    their owners'.

    Returns: (`Gradients`, `SwitchInputs`, (alpha, alpha_B, alpha_u), their rates)."""
    kernel, box, ndim = config.kernel, config.box, particles.ndim
    v, B, u, rho, h, c = st["v"], st["B"], st["u"], st["rho"], st["h"], st["c"]
    with_rate = _uses_acceleration(config)
    if with_rate and acceleration is None:
        acceleration = jnp.zeros_like(v)

    # pass 1: SPH gradient estimates for the switches
    def gradient_block(pairs, a):
        m_b = jnp.where(pairs.mask, gather(particles.m, pairs.idx), 0.0)
        F_a = kernel.gradient_inverse(pairs.r, a["inv_h"][:, None], ndim)
        v_ab = as_columns(a["v"]) - gather_vector(v, pairs.idx)
        B_ab = as_columns(a["B"]) - gather_vector(B, pairs.idx)
        a_ab = (as_columns(a["a"]) - gather_vector(acceleration, pairs.idx)
                if with_rate else None)
        return gradient_estimates(m_b, pairs.r, F_a[None] * pairs.rhat, F_a, v_ab, B_ab,
                                  a["u"], gather(u, pairs.idx), a["rho"],
                                  gather(rho, pairs.idx), a["omega"], a_ab)

    own = {k: st[k] for k in ("v", "B", "u", "rho", "omega", "inv_h")}
    if with_rate:
        own["a"] = acceleration
    grads = _blocks.map_rows(gradient_block, particles.x, st["nlist"], box, own,
                             _n_blocks(particles, st, config))
    Bmag = safe_sqrt(jnp.sum(B**2, axis=-1))
    inputs = SwitchInputs(
        h=h, rho=rho, u=u, sound_speed=c, fast_speed=jnp.sqrt(c**2 + Bmag**2 / rho),
        div_v=grads.div_v, curl_B=grads.curl_B_norm, div_B=grads.div_B,
        grad_B=grads.grad_B_norm, B=Bmag, laplacian_u=grads.laplacian_u,
        curl_v=grads.curl_v_norm if with_rate else None,
        div_v_rate=grads.div_v_rate if with_rate else None,
    )
    alpha, dalpha = config.viscosity.evaluate(particles.alpha, inputs)
    alpha_B, dalpha_B = config.resistivity.evaluate(particles.alpha_B, inputs)
    alpha_u, dalpha_u = config.conductivity.evaluate(particles.alpha_u, inputs)
    if rows.sharded:
        alphas = rows.refresh(jnp.stack([alpha, alpha_B, alpha_u], axis=-1))
        alpha, alpha_B, alpha_u = alphas[:, 0], alphas[:, 1], alphas[:, 2]

    return grads, inputs, (alpha, alpha_B, alpha_u), (dalpha, dalpha_B, dalpha_u)


def _force_pass(particles: Particles, config: Config, st: dict, alphas) -> dict:
    """Stage 3: the pair pass of the rates. Returns a dict of (N, 3) / (N,) arrays: dvdt,
    dBrhodt, dvdt_R, dudt, dedt, drhodt, dudt_dissipation, heating, vsig_max. With cleaning
    on, ``st["psi"]`` is psi = c_h psi_hat (N,)."""
    kernel, box, ndim = config.kernel, config.box, particles.ndim
    v, B = st["v"], st["B"]
    P, c, u, rho, h, inv_h, inv_omega, coef = (
        st[k] for k in ("P", "c", "u", "rho", "h", "inv_h", "inv_omega", "coef"))
    alpha, alpha_B, alpha_u = alphas
    psi = st.get("psi")

    # pass 2: momentum (13), induction (17), energy (16) / thermal, tensile correction
    # (14-15), dissipation and the signal speeds of the time step
    def force_block(pairs, a):
        r, rhat, nb = pairs.r, pairs.rhat, pairs.idx
        m_b = jnp.where(pairs.mask, gather(particles.m, nb), 0.0)
        v_a, B_a, v_b, B_b = (as_columns(a["v"]), as_columns(a["B"]), gather_vector(v, nb),
                              gather_vector(B, nb))
        P_b, c_b, u_b, rho_b, h_b, inv_h_b, inv_omega_b, coef_b = (
            gather(q, nb) for q in (P, c, u, rho, h, inv_h, inv_omega, coef))
        alpha_b, alphaB_b, alphau_b = (gather(q, nb) for q in (alpha, alpha_B, alpha_u))
        coef_a = a["coef"]
        F_a = kernel.gradient_inverse(r, a["inv_h"][:, None], ndim)
        F_b = kernel.gradient_inverse(r, inv_h_b, ndim)
        cf_a = fast_speed_along(a["c"][:, None], B_a, a["rho"][:, None], rhat)
        cf_b = fast_speed_along(c_b, B_b, rho_b, rhat)
        # computed once per pair slot, not once for each of the sums below
        F_a, F_b, cf_a, cf_b = _blocks.materialise((F_a, F_b, cf_a, cf_b), r[0, 0] >= 0)
        Fbar = 0.5 * (F_a * a["inv_omega"][:, None] + F_b * inv_omega_b)
        gradW_a = F_a[None] * rhat
        gradW_b = F_b[None] * rhat
        v_ab = v_a - v_b

        iso_a, aniso_a = stress_projections(a["P"][:, None], B_a, coef_a[:, None], gradW_a)
        iso_b, aniso_b = stress_projections(P_b, B_b, coef_b, gradW_b)
        dvdt = momentum_rate(m_b, iso_a, aniso_a, iso_b, aniso_b)
        dBrhodt = induction_rate(m_b, v_ab, B_a, gradW_a, coef_a)
        drhodt = density_rate(m_b, v_ab, gradW_a, a["omega"])
        dudt = thermal_energy_rate(m_b, v_ab, gradW_a, a["P"], coef_a)
        dedt = total_energy_rate(m_b, v_a, v_b, iso_a, aniso_a, iso_b, aniso_b)
        if config.borve_correction:  # subtract B_a (div B)_a, div B in the force's own form
            dvdt_divB = a["B"].T * divergence_B_symmetric(m_b, B_a, B_b, gradW_a, gradW_b,
                                                          coef_a, coef_b)[None]
            dvdt = dvdt - dvdt_divB
            if config.borve_energy == "kinetic":  # its work goes into e, u unchanged
                dedt = dedt - dot(a["v"].T, dvdt_divB)
            else:  # e unchanged (E conserved): the work comes out of u
                dudt = dudt + dot(a["v"].T, dvdt_divB)
        if config.cleaning != "none":  # -grad psi / rho, symmetric form (jspmhd.cleaning)
            dBrhodt_psi = cleaning_induction(m_b, a["psi"], gather(psi, nb), gradW_a, gradW_b,
                                             coef_a, coef_b)
            dBrhodt = dBrhodt + dBrhodt_psi
            dedt = dedt + dot(a["B"].T, dBrhodt_psi)  # B . d(B/rho)/dt: into e, u unchanged

        R = tensile_factor_or_zero(kernel, r, a["h"][:, None], h_b, config.hfact,
                                   config.tensile_eps, config.tensile_n)
        dvdt_R = tensile_acceleration(m_b, R, aniso_a, aniso_b)
        dvdt = dvdt + dvdt_R
        if config.tensile_energy == "paper":
            dedt = dedt + dot(a["v"].T, dvdt_R)  # (16): work of R goes into e, u unchanged
        else:  # R enters (16) like S: total energy conserved, the work heats the gas
            mR = m_b * R
            dedt = dedt - jnp.sum(mR * (dot(v_b, aniso_a) + dot(v_a, aniso_b)), axis=-1)
            dudt = dudt + jnp.sum(mR * dot(v_ab, aniso_a), axis=-1)

        diss = dissipation_rates(
            m_b=m_b, rhat=rhat, v_a=v_a, v_b=v_b, B_a=B_a, B_b=B_b, u_a=a["u"], u_b=u_b,
            P_a=a["P"], P_b=P_b, rho_a=a["rho"], rho_b=rho_b, Fbar=Fbar, cf_a=cf_a, cf_b=cf_b,
            alpha_a=a["alpha"], alpha_b=alpha_b, alphaB_a=a["alpha_B"], alphaB_b=alphaB_b,
            alphau_a=a["alpha_u"], alphau_b=alphau_b, beta=config.viscosity_beta,
            resistivity_signal=config.resistivity_signal,
        )
        vdotr = dot(v_ab, rhat, ndim)
        vsig = jnp.where(pairs.mask,
                         0.5 * (cf_a + cf_b + config.viscosity_beta * jnp.abs(vdotr)), 0.0)
        return dict(dvdt=(dvdt + diss.dvdt).T, dBrhodt=(dBrhodt + diss.dBrhodt).T,
                    dvdt_R=dvdt_R.T, dudt=dudt + diss.dudt, dedt=dedt + diss.dedt,
                    drhodt=drhodt, dudt_dissipation=diss.dudt, heating=diss.heating,
                    vsig_max=jnp.max(vsig, axis=1))

    own = {k: st[k] for k in ("v", "B", "P", "c", "u", "rho", "h", "inv_h", "inv_omega",
                              "coef", "omega")}
    own.update(alpha=alpha, alpha_B=alpha_B, alpha_u=alpha_u)
    if config.cleaning != "none":
        own["psi"] = psi

    def combine(main, tail):
        out = jax.tree.map(jnp.add, main, tail)
        out["vsig_max"] = jnp.maximum(main["vsig_max"], tail["vsig_max"])
        return out

    return _blocks.map_rows(force_block, particles.x, st["nlist"], box, own,
                            _n_blocks(particles, st, config), combine)


def _derivatives(particles: Particles, config: Config, acceleration=None) -> Derivatives:
    decomposition = getattr(config, "decomposition", None)
    if decomposition is None:
        return _evaluate(particles, config, acceleration)
    return _sharded_derivatives(particles, config, acceleration, decomposition)


def _evaluate(particles: Particles, config: Config, acceleration=None,
              rows=LOCAL) -> Derivatives:
    """The right-hand side on the rows of ``particles`` (``rows``: which of them this device
    owns, `jspmhd._halo`; its fields are then on all local rows, right on the own ones)."""
    st = _solved_state(particles, config, rows)
    grads, inputs, alphas, rates = _gradient_pass(particles, config, st, acceleration, rows)
    alpha, alpha_B, alpha_u = alphas
    dalpha, dalpha_B, dalpha_u = rates
    cleaning = config.cleaning != "none"
    c_h = (cleaning_speed(inputs.fast_speed, config.cleaning_overclean, config.cleaning_speed,
                          ~particles.fixed, rows.max) if cleaning else jnp.zeros_like(st["h"]))
    if cleaning:
        st = dict(st, psi=c_h * particles.psi)
    out = _force_pass(particles, config, st, alphas)
    h, rho, omega, P, c, u = (st[k] for k in ("h", "rho", "omega", "P", "c", "u"))
    nlist, dens = st["nlist"], st["density"]
    dvdt, dBrhodt, dvdt_R, dudt, dedt = (out[k] for k in ("dvdt", "dBrhodt", "dvdt_R", "dudt",
                                                          "dedt"))
    drhodt = out["drhodt"]
    dudt_dissipation = out["dudt_dissipation"]
    if cleaning:  # d(psi/c_h)/dt, div v from the continuity equation (jspmhd.cleaning)
        dpsidt, dpsidt_decay = psi_rate(particles.psi, c_h, grads.div_B, -drhodt / rho, h,
                                        config.cleaning_sigma)
        if config.cleaning_heating:  # the parabolic loss of E_psi heats the gas
            heat = -particles.psi * dpsidt_decay / rho
            dudt, dedt, dudt_dissipation = dudt + heat, dedt + heat, dudt_dissipation + heat
    else:
        dpsidt = dpsidt_decay = jnp.zeros_like(h)
    denergydt = dedt if particles.energy_variable == "total" else dudt

    # time step: C_cour h / max_b v_sig and C_force sqrt(h/|a|)
    vsig_max = jnp.maximum(out["vsig_max"], inputs.fast_speed)
    if cleaning:  # the cleaning wave (Phantom includes c_h in the signal speed)
        vsig_max = jnp.maximum(vsig_max, c_h)
    accel = safe_sqrt(jnp.sum(dvdt**2, axis=-1))
    dt_cour = config.courant * h / jnp.where(vsig_max > 0, vsig_max, 1.0)
    dt_cour = jnp.where(vsig_max > 0, dt_cour, jnp.inf)
    dt_force = config.force_factor * jnp.sqrt(h / jnp.where(accel > 0, accel, 1.0))
    dt_force = jnp.where(accel > 0, dt_force, jnp.inf)
    free = ~particles.fixed
    dt = rows.min(jnp.where(free, jnp.minimum(dt_cour, dt_force), jnp.inf))

    zero_fixed = lambda a: jnp.where(  # noqa: E731
        free.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0
    )
    return Derivatives(
        dvdt=zero_fixed(dvdt), dBrhodt=zero_fixed(dBrhodt), denergydt=zero_fixed(denergydt),
        dudt=zero_fixed(dudt), drhodt=drhodt, dalphadt=zero_fixed(dalpha),
        dalphaBdt=zero_fixed(dalpha_B), dalphaudt=zero_fixed(dalpha_u),
        dpsidt=zero_fixed(dpsidt), dpsidt_decay=zero_fixed(dpsidt_decay), cleaning_speed=c_h,
        dvdt_tensile=zero_fixed(dvdt_R), dudt_dissipation=zero_fixed(dudt_dissipation),
        dudt_heating=zero_fixed(out["heating"]),
        h=h, rho=rho, omega=omega, pressure=P, sound_speed=c, u=u,
        alpha=alpha, alpha_B=alpha_B, alpha_u=alpha_u, gradients=grads, dt=dt,
        neighbours=nlist, overflow=nlist.overflow, density_info=dens.info,
    )


# the fields of `Derivatives` that are not per particle
_SCALAR_FIELDS = ("dt", "overflow", "density_info", "neighbours")
# the per-row arrays of a `NeighbourList` (the rest are scalar statistics)
_LIST_ROWS = ("idx", "count", "tail_ids", "tail_idx")


def _sharded_derivatives(particles: Particles, config: Config, acceleration,
                         decomposition) -> Derivatives:
    """`_evaluate` in a slab decomposition (`jspmhd.sharding.SlabDecomposition`): each
    device evaluates its own particles with the halos it receives (`jspmhd._halo.SlabRows`)
    inside ``jax.shard_map``; the time step and the list statistics are reduced over the
    devices, and the list also overflows where the halo falls short of the search radius.
    The returned ``neighbours`` holds each device's local list, its rows concatenated (local
    indices: a diagnostic, not a global list)."""
    from jax.sharding import PartitionSpec as P

    mesh, axis = decomposition.mesh, decomposition.axis_name
    devices = mesh.devices.size
    n_own = particles.n // devices
    if particles.n % devices or not 1 <= decomposition.halo_rows <= n_own // 2:
        raise ValueError(
            f"decomposition: {particles.n} particles over {devices} devices with halos of "
            f"{decomposition.halo_rows} rows; the count must split evenly and the halos be "
            f"1 to {n_own // 2} rows (use jspmhd.sharding.decompose)")
    rows = SlabRows(axis_name=axis, devices=devices, n_own=n_own,
                    halo=decomposition.halo_rows, window=decomposition.window)
    has_acceleration = acceleration is not None

    def body(p_own, cfg, acc_own):
        local = jax.tree.map(rows.extend, p_own)
        acc = rows.extend(acc_own) if has_acceleration else None
        d = _evaluate(local, cfg, acc, rows)
        nlist = d.neighbours
        radius = cfg.neighbours.radius_factor * rows.all_max(jnp.max(p_own.h))
        # (this device's: the halo's and its grid's; reduced with the other statistics)
        short = jnp.maximum(rows.shortfall(p_own.x, radius, cfg.box),
                            nlist.max_halo_shortfall)
        stats = {f.name: getattr(nlist, f.name) for f in dataclasses.fields(nlist)
                 if f.name not in _LIST_ROWS + ("capacity",)}
        stats["overflow"] = (stats["overflow"] | (short > 0)).astype(jnp.int32)
        stats["max_halo_shortfall"] = short.astype(stats["max_halo_shortfall"].dtype)
        stats = {k: rows.all_max(v) for k, v in stats.items()}
        per_row = {f.name: jax.tree.map(rows.own, getattr(d, f.name))
                   for f in dataclasses.fields(d) if f.name not in _SCALAR_FIELDS}
        list_rows = {k: getattr(nlist, k) for k in _LIST_ROWS}
        scalars = dict(dt=d.dt, density_info=d.density_info, stats=stats)
        return per_row, list_rows, scalars

    specs_in = (P(axis), P(), P(axis) if has_acceleration else P())
    mapped = jax.shard_map(body, mesh=mesh, in_specs=specs_in,
                           out_specs=(P(axis), P(axis), P()), check_vma=False)
    per_row, list_rows, scalars = mapped(particles, config,
                                         acceleration if has_acceleration else jnp.zeros(()))
    stats = dict(scalars["stats"])
    overflow = stats.pop("overflow") > 0
    nlist = _nb.NeighbourList(capacity=config.neighbours, overflow=overflow, **list_rows,
                              **stats)
    h = per_row.pop("h")
    if config.checks == "raise":
        h = eqx.error_if(h, unconverged(config, scalars["density_info"], overflow),
                         _UNCONVERGED)
    return Derivatives(h=h, dt=scalars["dt"], overflow=overflow,
                       density_info=scalars["density_info"], neighbours=nlist, **per_row)


_derivatives_jit = eqx.filter_jit(_derivatives)


def internal_energy_on_host(energy, v, Brho, rho, energy_variable: str) -> np.ndarray:
    """`internal_energy` in numpy, from the arrays (N,), (N, 3), (N, 3), (N,) (host work:
    checks, IO; eager jax.numpy would compile each operation)."""
    energy = np.asarray(energy)
    if energy_variable == "thermal":
        return energy
    v, Brho, rho = np.asarray(v), np.asarray(Brho), np.asarray(rho)
    return energy - 0.5 * np.sum(v**2, axis=-1) - 0.5 * rho * np.sum(Brho**2, axis=-1)


def check_particles(particles: Particles, config: Config) -> None:
    """Host-side validation of a state; raises ValueError naming the bad quantity."""
    n, ndim = particles.x.shape if particles.x.ndim == 2 else (None, None)
    if ndim is None or ndim not in (1, 2, 3):
        raise ValueError(f"x: positions must have shape (N, ndim), ndim 1-3; got "
                         f"{particles.x.shape}")
    if ndim != config.box.ndim:
        raise ValueError(f"x: positions are {ndim}D but the box is {config.box.ndim}D")
    shapes = {"v": (n, 3), "Brho": (n, 3), "m": (n,), "energy": (n,), "h": (n,), "rho": (n,),
              "alpha": (n,), "alpha_B": (n,), "alpha_u": (n,), "fixed": (n,),
              "pressure": (n,), "psi": (n,)}
    for name, shape in shapes.items():
        got = getattr(particles, name).shape
        if got != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {got}")
    for name in ("x", "v", "Brho", "m", "energy", "h", "rho", "psi"):
        if not np.all(np.isfinite(np.asarray(getattr(particles, name)))):
            raise ValueError(f"{name}: contains NaN or infinite values")
    for name in ("m", "h", "rho"):
        if np.any(np.asarray(getattr(particles, name)) <= 0):
            raise ValueError(f"{name}: must be positive everywhere")
    u = internal_energy_on_host(particles.energy, particles.v, particles.Brho, particles.rho,
                                particles.energy_variable)
    if np.any(u < 0):
        raise ValueError(f"u: internal energy must be >= 0 (min {u.min():.3g})")
    config.box.check_support(config.kernel.support * float(np.max(np.asarray(particles.h))))


def _with_neighbours(particles: Particles, config: Config) -> Config:
    """``config`` with a neighbour capacity: sized here for an eager call, an error under a
    trace (sizing is host work). Shared by `derivatives` and `jspmhd.simulate`."""
    if config.neighbours is not None:
        return config
    if not is_concrete((particles, config)):
        raise ValueError("config.neighbours: no neighbour capacity set; size it on the host "
                         "with jspmhd.ensure_neighbours(particles, config)")
    return ensure_neighbours(particles, config)


def ensure_neighbours(particles: Particles, config: Config, **kwargs) -> Config:
    """Config with neighbour capacities sized for these particles (host side)."""
    if config.neighbours is not None:
        return config
    cap = _nb.size(particles.x, particles.h, config.box, support=config.kernel.support,
                   **kwargs)
    return config.replace(neighbours=cap)


def derivatives(particles: Particles, config: Config, acceleration=None) -> Derivatives:
    """All time derivatives of an SPMHD state (compiled on first call; jit-able).

    Args:
        particles: the `Particles` state (N particles, ndim = config.box.ndim).
        config: the `Config`; ``config.neighbours`` sizes the neighbour buffers (if it is
            None and the call is eager, they are allocated here).
        acceleration: (N, 3), the previous step's acceleration, for a switch that uses
            d(div v)/dt (`jspmhd.switches.CullenDehnen`; the integrators pass it); None:
            zero. Ignored by the other switches.

    Returns:
        `Derivatives`. A truncated neighbour list is an error: eager calls raise
        RuntimeError; under an outer ``jit`` ``config.checks="raise"`` makes the compiled
        program raise it (``eqx.error_if``) and ``"off"`` leaves ``result.overflow`` to the
        caller. A smoothing length that does not converge is an error in the same way.
    """
    config = _with_neighbours(particles, config)
    if is_concrete((particles, config)):
        check_particles(particles, config)
    result = _derivatives_jit(particles, config, _used_acceleration(config, acceleration))
    return checked(result, config, [(result.overflow, OVERFLOW)], where="derivatives")
