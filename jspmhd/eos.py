"""Equations of state. A user adds one by subclassing `AbstractEOS` and registering it."""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array

from ._host import as_float as _as_float

__all__ = ["AbstractEOS", "IdealGas", "Isothermal", "EOS", "register_eos"]


class AbstractEOS(eqx.Module):
    """An equation of state P(rho, u) with its adiabatic sound speed."""

    @abc.abstractmethod
    def pressure(self, rho: Array, u: Array) -> Array:
        """Pressure, same shape as rho."""

    @abc.abstractmethod
    def sound_speed(self, rho: Array, u: Array) -> Array:
        """Sound speed, same shape as rho."""

    def internal_energy(self, rho: Array, pressure: Array) -> Array:
        """Specific internal energy u from (rho, P), for setting up initial conditions."""
        raise NotImplementedError(f"{type(self).__name__} cannot invert P(rho, u)")

    def adiabatic_internal_energy(self, rho: Array, rho0: Array, u0: Array) -> Array:
        """u(rho) at the entropy of the state (rho0, u0): du = (P/rho^2) drho. Used by the
        Lagrangian (entropy held fixed)."""
        raise NotImplementedError(f"{type(self).__name__} has no adiabat")


class IdealGas(AbstractEOS):
    """P = (gamma - 1) rho u (eq. 6)."""

    gamma: Array

    def __init__(self, gamma=5.0 / 3.0):
        self.gamma = _as_float(gamma)

    def pressure(self, rho, u):
        return (self.gamma - 1.0) * rho * u

    def sound_speed(self, rho, u):
        # c = 0 for u <= 0, with a finite (zero) derivative there: sqrt is not evaluated at 0
        positive = u > 0
        u_safe = jnp.where(positive, u, 1.0)
        return jnp.where(positive, jnp.sqrt(self.gamma * (self.gamma - 1.0) * u_safe), 0.0)

    def internal_energy(self, rho, pressure):
        return pressure / ((self.gamma - 1.0) * rho)

    def adiabatic_internal_energy(self, rho, rho0, u0):
        return u0 * (rho / rho0) ** (self.gamma - 1.0)


class Isothermal(AbstractEOS):
    """P = c_s^2 rho with a fixed sound speed; u is carried but does not enter P."""

    sound_speed_value: Array

    def __init__(self, sound_speed=1.0):
        self.sound_speed_value = _as_float(sound_speed)

    def pressure(self, rho, u):
        return self.sound_speed_value**2 * rho

    def sound_speed(self, rho, u):
        return jnp.broadcast_to(self.sound_speed_value, jnp.shape(rho))

    def internal_energy(self, rho, pressure):
        return pressure / rho

    def adiabatic_internal_energy(self, rho, rho0, u0):
        return u0 + self.sound_speed_value**2 * jnp.log(rho / rho0)


EOS: dict[str, type[AbstractEOS]] = {"ideal": IdealGas, "isothermal": Isothermal}


def register_eos(name: str):
    """Class decorator: make an equation of state available by ``name``."""

    def deco(cls):
        EOS[name] = cls
        return cls

    return deco
