"""diffrax adapter: the SPMHD right-hand side as a `diffrax.ODETerm`.

The ODE state is `ODEState`, the evolved variables (x, v, Brho, energy, alpha, alpha_B,
alpha_u) plus the smoothing length h. h is NOT an independent variable: every evaluation
solves h and rho afresh (grad-h Newton-Raphson to ``config.density_tolerance``); the state's
h is only the initial guess of that solve (and sizes the neighbour search). It is evolved with
the continuity-equation estimate dh/dt = -h/(ndim rho) drho/dt so that the guess follows the
flow; its influence on the solution is at the level of the density tolerance, and the
implicit differentiation of the density solve gives it no gradient. Positions are not wrapped
during a solve (the neighbour search and pair separations use the minimum image); `solve`
wraps the final ones.

Any diffrax solver, step-size controller, ``SaveAt`` and adjoint can drive a run, e.g.::

    term, y0, args = ode_term(particles, config)
    sol = diffrax.diffeqsolve(term, diffrax.Heun(), 0.0, 0.1, 1e-3, y0, args=args,
                              adjoint=diffrax.RecursiveCheckpointAdjoint())
    final = particles_from_state(jax.tree.map(lambda a: a[-1], sol.ys), particles)

An evaluation whose neighbour list overflowed raises an error at run time (``eqx.error_if``)
unless ``check_overflow=False``: a solve never continues on a truncated list.
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._config import Config
from ._state import Particles
from .equations import _derivatives
from .integrate import with_cache

__all__ = ["ODEState", "ode_term", "particles_from_state", "solve", "state_from_particles",
           "vector_field"]

_OVERFLOW = ("neighbours: the neighbour list overflowed during a diffrax solve (a capacity is "
             "too small); re-size config.neighbours with jspmhd.neighbours.allocate")


class ODEState(eqx.Module):
    """The ODE state: x (N, ndim), v (N, 3), Brho (N, 3), energy, alpha, alpha_B, alpha_u,
    psi (the cleaning field psi/c_h) and h (N,) (h: the initial guess of the density solve,
    see the module doc)."""

    x: Array
    v: Array
    Brho: Array
    energy: Array
    alpha: Array
    alpha_B: Array
    alpha_u: Array
    psi: Array
    h: Array


def state_from_particles(particles: Particles) -> ODEState:
    """The `ODEState` of a `Particles`."""
    return ODEState(x=particles.x, v=particles.v, Brho=particles.Brho, energy=particles.energy,
                    alpha=particles.alpha, alpha_B=particles.alpha_B, alpha_u=particles.alpha_u,
                    psi=particles.psi, h=particles.h)


def particles_from_state(y: ODEState, template: Particles) -> Particles:
    """`Particles` with the evolved variables and h of ``y``; m, fixed and the cached rho,
    pressure from ``template`` (call `jspmhd.integrate.with_cache` after an evaluation, or
    use `solve`, for a consistent cache)."""
    return dataclasses.replace(template, x=y.x, v=y.v, Brho=y.Brho, energy=y.energy,
                               alpha=y.alpha, alpha_B=y.alpha_B, alpha_u=y.alpha_u, psi=y.psi,
                               h=y.h)


def vector_field(t, y: ODEState, args) -> ODEState:
    """dy/dt of the SPMHD equations (the diffrax vector field).

    Args:
        t: time (unused: the equations are autonomous).
        y: `ODEState`.
        args: ``(template, config, check_overflow)`` as returned by `ode_term`.

    Returns: `ODEState` of rates (x: v of the free particles, h: continuity estimate).
    """
    template, config, check_overflow = args
    p = particles_from_state(y, template)
    d = _derivatives(p, config)
    ndim = p.ndim
    dx = jnp.where(p.fixed[:, None], 0.0, y.v[:, :ndim])
    dh = -y.h * d.drhodt / (ndim * d.rho)
    rates = ODEState(x=dx, v=d.dvdt, Brho=d.dBrhodt, energy=d.denergydt, alpha=d.dalphadt,
                     alpha_B=d.dalphaBdt, alpha_u=d.dalphaudt, psi=d.dpsidt, h=dh)
    if check_overflow:
        rates = eqx.error_if(rates, d.overflow, _OVERFLOW)
    return rates


def ode_term(particles: Particles, config: Config, *, check_overflow: bool = True):
    """The SPMHD right-hand side for diffrax.

    Args:
        particles: the initial state (supplies m, fixed and the initial y).
        config: the `Config` (``config.neighbours`` must be set).
        check_overflow: raise (at run time) if a neighbour list overflows.

    Returns:
        ``(term, y0, args)``: a `diffrax.ODETerm` over `ODEState`, the initial state and the
        ``args`` to pass to ``diffrax.diffeqsolve``.
    """
    if config.neighbours is None:
        raise ValueError("config.neighbours: no neighbour capacity set; size it with "
                         "jspmhd.ensure_neighbours(particles, config)")
    return (diffrax.ODETerm(vector_field), state_from_particles(particles),
            (particles, config, check_overflow))


def solve(
    particles: Particles,
    config: Config,
    t_end,
    *,
    solver: diffrax.AbstractSolver | None = None,
    dt0=None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    saveat: diffrax.SaveAt | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    max_steps: int = 4096,
    t_start=0.0,
    check_overflow: bool = True,
) -> tuple[Particles, diffrax.Solution]:
    """Evolve ``particles`` with ``diffrax.diffeqsolve`` (jit-able, differentiable).

    Args:
        particles, config: initial state and config (``config.neighbours`` set).
        t_end: end time; t_start: start time.
        solver: any diffrax solver (default ``diffrax.Heun()``, second order).
        dt0: initial step; default for a constant step size: the stable step of the initial
            state (`jspmhd.Derivatives.dt`); None for adaptive controllers.
        stepsize_controller: default ``diffrax.ConstantStepSize()``.
        saveat: default ``SaveAt(t1=True)``.
        adjoint: default ``diffrax.RecursiveCheckpointAdjoint()``.
        max_steps: diffrax's step limit.
        check_overflow: raise if a neighbour list overflows.

    Returns:
        (the `Particles` at the last save time (t_end with the default ``saveat``), wrapped
        into the box, with h, rho and pressure from one more evaluation; the
        `diffrax.Solution`, whose ``ys`` is an `ODEState` stacked over the
        save times).
    """
    solver = diffrax.Heun() if solver is None else solver
    controller = diffrax.ConstantStepSize() if stepsize_controller is None \
        else stepsize_controller
    saveat = diffrax.SaveAt(t1=True) if saveat is None else saveat
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    term, y0, args = ode_term(particles, config, check_overflow=check_overflow)
    if dt0 is None and isinstance(controller, diffrax.ConstantStepSize):
        dt0 = _derivatives(particles, config).dt
    sol = diffrax.diffeqsolve(term, solver, t_start, t_end, dt0, y0, args=args,
                              stepsize_controller=controller, saveat=saveat, adjoint=adjoint,
                              max_steps=max_steps)
    y1 = jax.tree.map(lambda a: a[-1], sol.ys)
    final = particles_from_state(y1, particles)
    final = dataclasses.replace(final, x=config.box.wrap(final.x))
    final = with_cache(final, _derivatives(final, config), config)
    return final, sol
