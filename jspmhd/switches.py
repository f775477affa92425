"""Dissipation switches: how the per-particle viscosity, resistivity and conductivity
parameters alpha, alpha_B, alpha_u are set.

A switch is an equinox Module with float fields (pytree leaves, differentiable). It maps the
stored per-particle value and the local flow gradients (`SwitchInputs`) to the value used in
the dissipation terms and to the rate of the stored value. A strength of 0 (``alpha_max = 0``)
turns the term off. Add a switch by subclassing `AbstractSwitch` and `register_switch`.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array

from ._host import as_float as _as_float

__all__ = [
    "SwitchInputs",
    "AbstractSwitch",
    "Constant",
    "MorrisMonaghan",
    "PriceMonaghan2005",
    "TriccoPrice2013",
    "Price2008",
    "CullenDehnen",
    "SWITCHES",
    "register_switch",
]


class SwitchInputs(eqx.Module):
    """Per-particle quantities (all (N,) unless noted) that switches may use.

    Attributes:
        h: smoothing length.
        rho: density.
        u: specific internal energy.
        sound_speed: adiabatic sound speed c.
        fast_speed: sqrt(c^2 + v_A^2), the largest fast magnetosonic speed.
        div_v: SPH velocity divergence.
        curl_B: |curl B|.
        div_B: SPH divergence of B.
        grad_B: Frobenius norm of the SPH gradient tensor of B.
        B: |B|.
        laplacian_u: SPH (Brookshaw) Laplacian of u.
        curl_v: |curl v|, only for a switch with ``uses_acceleration`` (else None).
        div_v_rate: d(div v)/dt = div a - d_i v^j d_j v^i with the acceleration of the
            previous step (zero at the first evaluation, and where no acceleration is
            passed: `jspmhd.equations` outside a time step, the diffrax solvers), only for
            a switch with ``uses_acceleration`` (else None).
    """

    h: Array
    rho: Array
    u: Array
    sound_speed: Array
    fast_speed: Array
    div_v: Array
    curl_B: Array
    div_B: Array
    grad_B: Array
    B: Array
    laplacian_u: Array
    curl_v: Array | None = None
    div_v_rate: Array | None = None


class AbstractSwitch(eqx.Module):
    """Base class. ``alpha_min``/``alpha_max`` bound the parameter; ``alpha_max = 0`` is off.

    Class attribute ``uses_acceleration`` (False): True for a switch that reads
    ``inputs.curl_v`` and ``inputs.div_v_rate``; the gradient pass then also estimates the
    velocity gradient tensor and the divergence of the previous step's acceleration."""

    alpha_min: eqx.AbstractVar[Array]
    alpha_max: eqx.AbstractVar[Array]
    uses_acceleration = False

    def initial(self, n: int) -> Array:
        """Initial stored values, (n,). Default: alpha_max (strongest, safe at t = 0)."""
        return jnp.full((n,), 1.0) * self.alpha_max

    @abc.abstractmethod
    def evaluate(self, alpha: Array, inputs: SwitchInputs) -> tuple[Array, Array]:
        """Args: alpha, stored values (N,); inputs: `SwitchInputs`.

        Returns: (value used in the dissipation terms (N,), d alpha/dt (N,)).
        """


class Constant(AbstractSwitch):
    """No switch: alpha = alpha_max everywhere (ndspmhd's alpha_B = 1 setting)."""

    alpha_min: Array
    alpha_max: Array

    def __init__(self, alpha=1.0):
        self.alpha_max = _as_float(alpha)
        self.alpha_min = _as_float(alpha)

    def evaluate(self, alpha, inputs):
        value = jnp.broadcast_to(self.alpha_max, alpha.shape)
        return value, jnp.zeros_like(alpha)


class _DecayingSwitch(AbstractSwitch):
    """d alpha/dt = -(alpha - alpha_min)/tau + S (alpha_max - alpha), 1/tau = decay c_f / h."""

    alpha_min: Array
    alpha_max: Array
    decay: Array

    def __init__(self, alpha_min=0.1, alpha_max=1.0, decay=0.1):
        self.alpha_min = _as_float(alpha_min)
        self.alpha_max = _as_float(alpha_max)
        self.decay = _as_float(decay)

    def initial(self, n):
        return jnp.full((n,), 1.0) * self.alpha_max

    @abc.abstractmethod
    def source(self, inputs: SwitchInputs) -> Array:
        """Source rate S >= 0, (N,)."""

    def evaluate(self, alpha, inputs):
        inv_tau = self.decay * inputs.fast_speed / inputs.h
        rate = -(alpha - self.alpha_min) * inv_tau + self.source(inputs) * (self.alpha_max - alpha)
        value = jnp.clip(alpha, 0.0, self.alpha_max)
        return value, rate


class MorrisMonaghan(_DecayingSwitch):
    """Morris & Monaghan (1997) viscosity switch, S = max(-div v, 0); alpha_min 0.1, max 1."""

    def source(self, inputs):
        return jnp.maximum(-inputs.div_v, 0.0)


class PriceMonaghan2005(_DecayingSwitch):
    """Price & Monaghan (2005) resistivity switch, S = max(|curl B|, |div B|)/sqrt(rho)."""

    def __init__(self, alpha_min=0.0, alpha_max=1.0, decay=0.1):
        super().__init__(alpha_min, alpha_max, decay)

    def source(self, inputs):
        return jnp.maximum(inputs.curl_B, jnp.abs(inputs.div_B)) / jnp.sqrt(inputs.rho)


class Price2008(_DecayingSwitch):
    """Price (2008) conductivity switch, S = h |laplacian u| / sqrt(u)."""

    def __init__(self, alpha_min=0.0, alpha_max=1.0, decay=0.1):
        super().__init__(alpha_min, alpha_max, decay)

    def source(self, inputs):
        return inputs.h * jnp.abs(inputs.laplacian_u) / jnp.sqrt(jnp.maximum(inputs.u, 1e-300))


class TriccoPrice2013(AbstractSwitch):
    """Tricco & Price (2013): alpha_B = min(h |grad B| / |B|, alpha_max), instantaneous."""

    alpha_min: Array
    alpha_max: Array

    def __init__(self, alpha_min=0.0, alpha_max=1.0):
        self.alpha_min = _as_float(alpha_min)
        self.alpha_max = _as_float(alpha_max)

    def evaluate(self, alpha, inputs):
        Bsafe = jnp.where(inputs.B > 0, inputs.B, 1.0)
        ratio = jnp.where(inputs.B > 0, inputs.h * inputs.grad_B / Bsafe, 0.0)
        value = jnp.clip(ratio, self.alpha_min, self.alpha_max)
        return value, jnp.zeros_like(alpha)


class CullenDehnen(AbstractSwitch):
    """Cullen & Dehnen (2010) viscosity switch in Phantom's form (Price et al. 2018): alpha
    follows the rate of compression, so that it is high ahead of a shock and low in smooth
    compressions, in rotation and behind the shock.

        A         = xi max(-d(div v)/dt, 0)
        xi        = d^2 / (d^2 + |curl v|^2),  d = max(-div v, 0)   (1 where both vanish)
        alpha_loc = min(10 h^2 A / c_s^2, alpha_max)   (at least alpha_min)
        alpha     = alpha_loc where alpha_loc > alpha, else decays to it on h / (decay c_f)

    d(div v)/dt = div a - d_i v^j d_j v^i with the acceleration a of the previous step, as
    Phantom computes it; c_s is the sound speed, c_f the fast speed.

    The rise is immediate in the value used (max(alpha, alpha_loc)); the stored value
    follows it at the rate (alpha_loc - alpha) c_f / h, i.e. within a few steps, so that no
    time step enters the rate.
    """

    alpha_min: Array
    alpha_max: Array
    decay: Array
    uses_acceleration = True

    def __init__(self, alpha_min=0.0, alpha_max=1.0, decay=0.1):
        self.alpha_min = _as_float(alpha_min)
        self.alpha_max = _as_float(alpha_max)
        self.decay = _as_float(decay)

    def initial(self, n):
        return jnp.full((n,), 1.0) * self.alpha_min

    def local(self, inputs: SwitchInputs) -> Array:
        """alpha_loc (N,), before the bounds."""
        d2 = jnp.maximum(-inputs.div_v, 0.0) ** 2
        total = d2 + inputs.curl_v**2
        xi = jnp.where(total > 0, d2 / jnp.where(total > 0, total, 1.0), 1.0)
        source = 10.0 * inputs.h**2 * xi * jnp.maximum(-inputs.div_v_rate, 0.0)
        c2 = inputs.sound_speed**2
        return jnp.where(c2 > 0, source / jnp.where(c2 > 0, c2, 1.0), 0.0)

    def evaluate(self, alpha, inputs):
        alpha_loc = jnp.clip(self.local(inputs), self.alpha_min, self.alpha_max)
        inv_tau = inputs.fast_speed / inputs.h
        rate = jnp.where(alpha_loc > alpha, 1.0, self.decay) * (alpha_loc - alpha) * inv_tau
        value = jnp.clip(jnp.maximum(alpha, alpha_loc), 0.0, self.alpha_max)
        return value, rate


SWITCHES: dict[str, type[AbstractSwitch]] = {
    "constant": Constant,
    "morris-monaghan": MorrisMonaghan,
    "price-monaghan-2005": PriceMonaghan2005,
    "tricco-price-2013": TriccoPrice2013,
    "price-2008": Price2008,
    "cullen-dehnen": CullenDehnen,
}


def register_switch(name: str):
    """Class decorator: make a switch available by ``name``."""

    def deco(cls):
        SWITCHES[name] = cls
        return cls

    return deco
