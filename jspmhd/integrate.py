"""Time integrators: one SPMHD time step as a pure, jit-able function.

An integrator advances the evolved variables of `Particles` - positions ``x``, velocities
``v``, ``Brho`` = B/rho, ``energy``, the switch values ``alpha``, ``alpha_B``,
``alpha_u`` and the cleaning field ``psi`` - by one step ``dt``. Every integrator here
costs ONE right-hand-side evaluation (`jspmhd.equations.derivatives`) per step: the rates
at the start of a step are those of the previous step's evaluation, carried from step to
step as `Rates` (``init`` computes the first ones).

After a step the cached ``h`` and ``rho`` of the particles are those of the step's
evaluation (the density solve at the new positions for `Leapfrog`), and ``pressure`` is
recomputed from the equation of state with the new energy, so that a state is always ready
to be written out or evaluated again (``h`` is the initial guess of the next density solve).

Fixed (boundary) particles have zero rates (`jspmhd.equations.derivatives` sets them) and are not
drifted either, so they do not move at all. Positions are wrapped into the box on periodic
axes after every drift (`Box.wrap`).
"""

from __future__ import annotations

import abc
import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._config import Config
from ._state import Particles
from .equations import (
    Derivatives,
    _derivatives,
    _used_acceleration,
    _uses_acceleration,
    internal_energy,
)

__all__ = [
    "AbstractIntegrator",
    "INTEGRATORS",
    "Leapfrog",
    "PredictorCorrector",
    "Rates",
    "drift",
    "evaluate",
    "get_integrator",
    "kick",
    "predict_smoothing_length",
    "with_cache",
]


class Rates(eqx.Module):
    """Time derivatives of the evolved variables from one evaluation (the carried state).

    Attributes:
        dvdt: acceleration (N, 3).
        dBrhodt: d(B/rho)/dt (N, 3).
        denergydt: rate of ``particles.energy`` (N,).
        dalphadt, dalphaBdt, dalphaudt: switch rates (N,).
        dpsidt: rate of the cleaning field psi/c_h (N,) (zeros without cleaning).
        dt: the largest stable time step from that evaluation (scalar),
            min(C_cour h / v_sig, C_force sqrt(h / |a|)).
        dlnrhodt: (d rho/dt) / rho (N,), which gives dh/dt = -(h / ndim) dlnrho/dt at
            constant h rho^(1/ndim): only the first guess of the next h solve uses it (the
            solved h does not depend on the guess beyond the solve's tolerance; zero gives
            the previous h as the guess).
    """

    dvdt: Array
    dBrhodt: Array
    denergydt: Array
    dalphadt: Array
    dalphaBdt: Array
    dalphaudt: Array
    dt: Array
    dlnrhodt: Array = None
    dpsidt: Array = None

    def __post_init__(self):
        # rates stored before these existed: zeros (no h prediction; no cleaning)
        if self.dlnrhodt is None:
            self.dlnrhodt = jnp.zeros_like(self.denergydt)
        if self.dpsidt is None:
            self.dpsidt = jnp.zeros_like(self.denergydt)

    @classmethod
    def from_derivatives(cls, deriv: Derivatives) -> Rates:
        """The `Rates` part of a `jspmhd.Derivatives`."""
        return cls(
            dvdt=deriv.dvdt, dBrhodt=deriv.dBrhodt, denergydt=deriv.denergydt,
            dalphadt=deriv.dalphadt, dalphaBdt=deriv.dalphaBdt, dalphaudt=deriv.dalphaudt,
            dt=deriv.dt, dlnrhodt=deriv.drhodt / deriv.rho, dpsidt=deriv.dpsidt,
        )


def kick(particles: Particles, rates: Rates, dt) -> Particles:
    """v, Brho, energy, the alphas and psi advanced by ``dt`` times ``rates`` (x unchanged)."""
    return dataclasses.replace(
        particles,
        v=particles.v + dt * rates.dvdt,
        Brho=particles.Brho + dt * rates.dBrhodt,
        energy=particles.energy + dt * rates.denergydt,
        alpha=particles.alpha + dt * rates.dalphadt,
        alpha_B=particles.alpha_B + dt * rates.dalphaBdt,
        alpha_u=particles.alpha_u + dt * rates.dalphaudt,
        psi=particles.psi + dt * rates.dpsidt,
    )


def predict_smoothing_length(particles: Particles, rates: Rates, dt) -> Particles:
    """``h`` advanced by ``dt`` along dh/dt = -(h / ndim) dlnrho/dt (h rho^(1/ndim) constant,
    exact in exp form), as the first guess of the next h solve: one Newton iteration fewer
    than starting from the previous h, the solved h is the same to the solve's tolerance."""
    return dataclasses.replace(
        particles, h=particles.h * jnp.exp(-dt * rates.dlnrhodt / particles.ndim))


def drift(particles: Particles, velocity: Array, dt, config: Config) -> Particles:
    """Positions advanced by ``dt * velocity[:, :ndim]`` (fixed particles only with
    ``config.drift_fixed``, and then with their own velocity), then wrapped into the box on
    periodic axes."""
    ndim = particles.ndim
    x = particles.x + dt * velocity[:, :ndim]
    x_fixed = particles.x + dt * particles.v[:, :ndim] if config.drift_fixed else particles.x
    x = jnp.where(particles.fixed[:, None], x_fixed, x)
    return dataclasses.replace(particles, x=config.box.wrap(x))


def with_cache(particles: Particles, deriv: Derivatives, config: Config) -> Particles:
    """``h`` and ``rho`` from ``deriv``; ``pressure`` from the EOS at that rho and the
    particles' own energy."""
    rho = deriv.rho
    pressure = config.eos.pressure(rho, internal_energy(particles, rho))
    return dataclasses.replace(particles, h=deriv.h, rho=rho, pressure=pressure)


# inline=True: the jaxpr is traced once per (shapes, static config) and then inlined into
# every caller's trace, so the program is the one without a jit boundary (a nested jit kept
# XLA from fusing the rates into the integrator and the diagnostics: +5 ms per Orszag-Tang
# 128^2 step), while a second trace of the same evaluation (the loop state's shapes, then
# the loop; a re-allocation's chunk) reuses the first one's jaxpr
_inlined_derivatives = jax.jit(_derivatives, inline=True)


def evaluate(particles: Particles, config: Config, acceleration=None) -> Derivatives:
    """One right-hand-side evaluation (the jit-able core of `jspmhd.equations.derivatives`; no host
    checks, ``config.neighbours`` must be set). ``acceleration`` (N, 3): the previous step's,
    for a switch that uses d(div v)/dt (`jspmhd.switches.CullenDehnen`; None: zero); it is
    passed only where a switch uses it, so that other programs stay as they are.

    Inlined into the caller's trace (`jax.jit` with ``inline=True``: the same program as
    without it, traced once per shapes and static settings)."""
    if acceleration is None and _uses_acceleration(config):
        # zero as an array, not None: the initial evaluation (the loop state's shapes) and
        # the loop's steps then trace one evaluation, which the second reuses
        acceleration = jnp.zeros_like(particles.v)
    return _inlined_derivatives(particles, config, _used_acceleration(config, acceleration))


class AbstractIntegrator(eqx.Module):
    """Base class of the time integrators (``init`` / ``step``, both pure and jit-able).

    Class attributes:
        name: registry name (``"leapfrog"``).
        order: formal order of accuracy in dt.
    """

    name = "abstract"
    order = 0

    def init(self, particles: Particles, config: Config) -> tuple[Particles, Rates, Derivatives]:
        """Evaluate the rates at the initial state.

        Returns:
            (particles with the cache h, rho, pressure of that evaluation, their `Rates`, the
            full `Derivatives`).
        """
        deriv = evaluate(particles, config)
        return with_cache(particles, deriv, config), Rates.from_derivatives(deriv), deriv

    @abc.abstractmethod
    def step(
        self, particles: Particles, rates: Rates, dt, config: Config
    ) -> tuple[Particles, Rates, Derivatives]:
        """Advance by one step.

        Args:
            particles: the state at time t (cache consistent, e.g. from ``init``/``step``).
            rates: the carried `Rates` (from ``init`` or the previous ``step``).
            dt: the step (scalar, may be traced).
            config: the `Config` (``config.neighbours`` set).

        Returns:
            (state at t + dt, `Rates` to carry into the next step, the `Derivatives` of this
            step's evaluation; its ``overflow`` flag says whether the step is valid).
        """

    def step_or_init(
        self, particles: Particles, rates: Rates, dt, config: Config, initialise
    ) -> tuple[Particles, Rates, Derivatives]:
        """``init(particles)`` where ``initialise`` is True, else ``step``, with ONE
        right-hand-side evaluation in the traced program.

        A loop that starts with its initial evaluation as a first slot compiles the
        evaluation once instead of twice (an init before the loop and a step in it); the
        evaluation is most of the compile time of a run. The initial evaluation is a step of
        dt = 0 from zero rates, which evaluates the rates at the given state for any explicit
        one-evaluation integrator (kick and drift by 0 leave the state as it is, `drift`'s
        wrap keeps positions inside the box bit for bit); the returned state is
        ``init``'s exactly. An integrator for which a zero step evaluates elsewhere
        overrides this method.

        Args: as `step`; initialise: bool scalar (may be traced).

        Returns: as `step` (as `init` where ``initialise``).
        """
        dt = jnp.where(initialise, jnp.zeros_like(dt), dt)
        rates = jax.tree.map(lambda r: jnp.where(initialise, jnp.zeros_like(r), r), rates)
        new, new_rates, deriv = self.step(particles, rates, dt, config)
        start = with_cache(particles, deriv, config)
        new = jax.tree.map(lambda a, b: jnp.where(initialise, a, b), start, new)
        return new, new_rates, deriv


class Leapfrog(AbstractIntegrator):
    """Kick-drift-kick leapfrog as in Phantom (second order, one evaluation per step).

    With q any of v, Brho, energy, alpha, alpha_B, alpha_u, psi and dq/dt their rates::

        q^(1/2) = q^n + dt/2 dq^n                  (kick)
        x^(n+1) = x^n + dt v^(1/2)                 (drift; wrapped)
        q*      = q^(1/2) + dt/2 dq^n              (prediction, = q^n + dt dq^n)
        dq^(n+1) = rates(x^(n+1), q*)              (one evaluation; velocity-dependent terms
                                                    use the predicted v*)
        q^(n+1) = q^(1/2) + dt/2 dq^(n+1)          (corrector kick)

    ``dq^(n+1)`` is carried into the next step. The cached h and rho after the step are the
    density solve at x^(n+1), i.e. consistent with the new positions.
    """

    name = "leapfrog"
    order = 2

    def step(self, particles, rates, dt, config):
        half = kick(particles, rates, 0.5 * dt)
        half = drift(half, half.v, dt, config)
        predicted = predict_smoothing_length(kick(half, rates, 0.5 * dt), rates, dt)
        deriv = evaluate(predicted, config, rates.dvdt)
        new_rates = Rates.from_derivatives(deriv)
        new = kick(half, new_rates, 0.5 * dt)
        return with_cache(new, deriv, config), new_rates, deriv


class PredictorCorrector(AbstractIntegrator):
    """ndspmhd's mid-point predictor-corrector (second order, one evaluation per step).

    With the carried rates dq^(n-1/2) (of the previous step's mid-point evaluation)::

        x^(n+1/2) = x^n + dt/2 v^n,  q^(n+1/2) = q^n + dt/2 dq^(n-1/2)   (predictor)
        dq^(n+1/2) = rates(x^(n+1/2), q^(n+1/2))                        (one evaluation)
        x^(n+1) = x^n + dt v^(n+1/2),  q^(n+1) = q^n + dt dq^(n+1/2)    (corrector)

    The cached h and rho after a step are those of the mid-point evaluation (as in
    ndspmhd), so they lag the positions by dt/2. `Leapfrog` is the default: its cache is
    consistent and on a linear sound wave its error is ~1.7x smaller at equal dt.
    """

    name = "predictor-corrector"
    order = 2

    def step(self, particles, rates, dt, config):
        mid = drift(kick(particles, rates, 0.5 * dt), particles.v, 0.5 * dt, config)
        # the cached h is the previous mid-point's, a full dt before this one
        deriv = evaluate(predict_smoothing_length(mid, rates, dt), config, rates.dvdt)
        new_rates = Rates.from_derivatives(deriv)
        new = drift(kick(particles, new_rates, dt), mid.v, dt, config)
        return with_cache(new, deriv, config), new_rates, deriv


INTEGRATORS: dict[str, type[AbstractIntegrator]] = {
    Leapfrog.name: Leapfrog,
    PredictorCorrector.name: PredictorCorrector,
}


def get_integrator(integrator: str | AbstractIntegrator | None) -> AbstractIntegrator:
    """An integrator instance from a name, an instance or None (`Leapfrog`)."""
    if integrator is None:
        return Leapfrog()
    if isinstance(integrator, AbstractIntegrator):
        return integrator
    if integrator not in INTEGRATORS:
        raise ValueError(
            f"integrator: unknown {integrator!r}; allowed: {', '.join(INTEGRATORS)}"
        )
    return INTEGRATORS[integrator]()
