"""`Config`: every numerical parameter of a run.

Float parameters are pytree leaves (so ``jax.grad`` can differentiate a run with respect to
them); structural choices (kernel, energy variable, neighbour capacities, tolerances of the
h solve) are static fields.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array

from ._host import as_float as _float
from ._state import Box
from .eos import EOS, AbstractEOS, IdealGas
from .kernels import KERNELS, AbstractKernel, CubicSpline, get_kernel
from .switches import (
    SWITCHES,
    AbstractSwitch,
    MorrisMonaghan,
    Price2008,
    TriccoPrice2013,
)

__all__ = ["Config"]

ENERGY_VARIABLES = ("total", "thermal")
TENSILE_ENERGY = ("paper", "conservative")
BORVE_ENERGY = ("kinetic", "conservative")
RESISTIVITY_SIGNALS = ("fast", "shear", "velocity")
CHECKS = ("raise", "off")
CLEANING = ("none", "hyperbolic")
CLEANING_SPEEDS = ("local", "global")


def _concrete(x) -> np.ndarray | None:
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # noqa: BLE001 - abstract values under transforms
        return None


class Config(eqx.Module):
    """Numerical parameters of an SPMHD run (seed defaults: Price & Monaghan).

    Attributes:
        box: the `Box` (bounds and periodicity).
        eos: equation of state (`IdealGas(gamma)` by default, gamma = 5/3).
        kernel: smoothing kernel (static), M4 cubic spline by default.
        hfact: h = hfact (m/rho)^(1/ndim) (1.2).
        tensile_eps, tensile_n: the tensile-instability correction R = eps (W_ab/W(dp))^n,
            eqs. (14)-(15) (0.8, 5); eps = 0 turns it off.
        tensile_energy: ``"paper"`` (eq. 16: the work of R goes with the kinetic energy into
            e, u unchanged) or ``"conservative"`` (R enters (16) like S: total energy is
            conserved exactly and the work of R heats the gas). Static.
        viscosity, resistivity, conductivity: dissipation switches (`jspmhd.switches`) with
            their strengths; ``alpha_max = 0`` turns a term off.
        borve_correction: subtract B_a (div B)_a, with div B in the symmetric form of the
            force, from the acceleration (Borve, Omang & Trulsen 2001; Phantom does it). The
            anisotropic force (13) contains that term; removing it cures the tensile
            instability at every beta (the grid-scale mode of beta < 1 regions) at the price
            of exact momentum conservation (the error is proportional to div B). Static,
            False (the paper).
        borve_energy: where the work of the Borve term goes: ``"kinetic"`` (into e with the
            kinetic energy, u unchanged, like eq. (16) for R: the total energy changes by
            that work) or ``"conservative"`` (e unchanged: the total energy is conserved
            exactly and the work is taken from, or given to, the thermal energy). Static.
        resistivity_signal: signal speed of the artificial resistivity: ``"fast"`` (the
            viscosity's v_sig, Price & Monaghan 2004a, the paper) or ``"shear"``
            (|v_ab x r_hat|, Price et al. 2018 as in Phantom: vanishes in uniform flows and
            for compression, far less diffusive for transverse fields) or ``"velocity"``
            (|v_a - v_b|, the full relative speed, ndspmhd's choice for shock tubes with a
            fixed alpha_B). Static.
        drift_fixed: move ``fixed`` particles with their own velocity (inflow boundaries);
            False keeps them in place. Static.
        checks: ``"raise"``: runtime checks inside compiled code (``eqx.error_if``: the h
            solve did not converge) raise; ``"off"``: they are not traced (vmapped parameter
            scans, where one bad member must not abort the batch). Static.
        cleaning: divergence cleaning of B (`jspmhd.cleaning`): ``"none"`` (the paper) or
            ``"hyperbolic"`` (constrained hyperbolic/parabolic cleaning, Tricco & Price 2012,
            with psi/c_h evolved, Tricco, Price & Bate 2016, as in Phantom). Static.
        cleaning_sigma: the parabolic decay factor sigma, 1/tau = sigma c_h / h (1.0, as
            Phantom's psidecayfac); 0 turns the parabolic term off.
        cleaning_overclean: c_h = cleaning_overclean times the fast speed sqrt(c^2 + v_A^2)
            (1.0, as Phantom's overcleanfac); it enters the time step.
        cleaning_speed: ``"local"`` (c_h from each particle's own fast speed, TPB16) or
            ``"global"`` (the largest fast speed of the free particles for all, TP12).
            Static.
        cleaning_heating: put the energy the parabolic term removes into u (heating
            sigma c_h (psi/c_h)^2/(rho h) >= 0 per particle), so that E + E_psi is conserved
            by the whole cleaning; False (Phantom): that energy leaves the system. Static.
        viscosity_beta: beta in the signal velocity v_sig = (c_a + c_b - beta v_ab.r)/2 (2).
        courant: C_cour of the time step (0.3); force_factor: C_force (0.25).
        energy_variable: ``"total"`` (e = v^2/2 + u + B^2/2rho, eq. 16) or ``"thermal"`` (u).
        density_tolerance: relative tolerance of the Newton-Raphson h solve (1e-8), no
            tighter than the precision allows (`jspmhd.density.tolerance_for`: float32 runs
            use 7.6e-6). Static.
        max_density_iterations: iteration limit of that solve (50). Static.
        neighbours: `jspmhd.neighbours.NeighbourCapacity` (static) sizing the neighbour
            buffers, set by the problem setup from `jspmhd.neighbours.allocate`.
        block_size: rows of the neighbour list per block of the pair passes (static; None:
            about 2^15 pair slots per block in float64, 2^16 in float32: bounded
            temporaries, few kernel launches; a multiple of 64 is taken as one row more,
            which keeps the block's temporaries out of each other's cache sets). Results
            depend on it at round-off level only (how XLA orders a row's sum).
        decomposition: None (default: the arrays are evaluated as they are, on one device
            or partitioned by XLA), or a `jspmhd.sharding.SlabDecomposition` (static): each
            device evaluates its own slab of particles with the halos it receives (set by
            `jspmhd.sharding.decompose`, as ``run(..., devices=N)`` does).
    """

    box: Box
    eos: AbstractEOS = eqx.field(default_factory=IdealGas)
    kernel: AbstractKernel = eqx.field(static=True, default_factory=CubicSpline)
    hfact: Array = eqx.field(default=1.2, converter=_float)
    tensile_eps: Array = eqx.field(default=0.8, converter=_float)
    tensile_n: Array = eqx.field(default=5.0, converter=_float)
    tensile_energy: str = eqx.field(static=True, default="paper")
    borve_correction: bool = eqx.field(static=True, default=False)
    borve_energy: str = eqx.field(static=True, default="kinetic")
    resistivity_signal: str = eqx.field(static=True, default="fast")
    drift_fixed: bool = eqx.field(static=True, default=False)
    checks: str = eqx.field(static=True, default="raise")
    cleaning: str = eqx.field(static=True, default="none")
    cleaning_sigma: Array = eqx.field(default=1.0, converter=_float)
    cleaning_overclean: Array = eqx.field(default=1.0, converter=_float)
    cleaning_speed: str = eqx.field(static=True, default="local")
    cleaning_heating: bool = eqx.field(static=True, default=False)
    viscosity: AbstractSwitch = eqx.field(default_factory=MorrisMonaghan)
    resistivity: AbstractSwitch = eqx.field(default_factory=TriccoPrice2013)
    conductivity: AbstractSwitch = eqx.field(default_factory=Price2008)
    viscosity_beta: Array = eqx.field(default=2.0, converter=_float)
    courant: Array = eqx.field(default=0.3, converter=_float)
    force_factor: Array = eqx.field(default=0.25, converter=_float)
    energy_variable: str = eqx.field(static=True, default="total")
    density_tolerance: float = eqx.field(static=True, default=1e-8)
    max_density_iterations: int = eqx.field(static=True, default=50)
    neighbours: Any = eqx.field(static=True, default=None)
    block_size: int | None = eqx.field(static=True, default=None)
    decomposition: Any = eqx.field(static=True, default=None)

    def __check_init__(self):
        self.validate()

    # -- conveniences -------------------------------------------------------------------
    @property
    def ndim(self) -> int:
        return self.box.ndim

    @property
    def gamma(self) -> Array:
        """Adiabatic index of the equation of state (if it has one)."""
        return self.eos.gamma

    def ideal(self) -> Config:
        """The same config with every term outside the action off, i.e. the conservative
        equations that the Lagrangian derives (`jspmhd.lagrangian`): artificial viscosity,
        resistivity and conductivity (``Constant(0)`` switches), the tensile correction
        (``tensile_eps = 0``), the Borve source-term correction
        (``borve_correction = False``) and divergence cleaning (``cleaning = "none"``: psi
        is not part of the action). Everything else (kernel, EOS, hfact, box, time-step
        factors, neighbour capacity) is kept."""
        from .switches import Constant

        return dataclasses.replace(
            self, viscosity=Constant(0.0), resistivity=Constant(0.0),
            conductivity=Constant(0.0), tensile_eps=0.0, borve_correction=False,
            cleaning="none",
        )

    def validate(self) -> None:
        """Raise ValueError naming the parameter if a concrete value is out of range."""
        if self.energy_variable not in ENERGY_VARIABLES:
            raise ValueError(
                f"energy_variable: got {self.energy_variable!r}; allowed: {ENERGY_VARIABLES}"
            )
        if self.tensile_energy not in TENSILE_ENERGY:
            raise ValueError(
                f"tensile_energy: got {self.tensile_energy!r}; allowed: {TENSILE_ENERGY}"
            )
        if self.borve_energy not in BORVE_ENERGY:
            raise ValueError(
                f"borve_energy: got {self.borve_energy!r}; allowed: {BORVE_ENERGY}")
        if self.resistivity_signal not in RESISTIVITY_SIGNALS:
            raise ValueError(f"resistivity_signal: got {self.resistivity_signal!r}; allowed: "
                             f"{RESISTIVITY_SIGNALS}")
        if self.cleaning not in CLEANING:
            raise ValueError(f"cleaning: got {self.cleaning!r}; allowed: {CLEANING}")
        if self.cleaning_speed not in CLEANING_SPEEDS:
            raise ValueError(f"cleaning_speed: got {self.cleaning_speed!r}; allowed: "
                             f"{CLEANING_SPEEDS}")
        if self.checks not in CHECKS:
            raise ValueError(f"checks: got {self.checks!r}; allowed: {CHECKS}")
        for name in ("borve_correction", "drift_fixed", "cleaning_heating"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name}: must be True or False, got {getattr(self, name)!r}")
        if not isinstance(self.kernel, AbstractKernel):
            raise ValueError(f"kernel: allowed: {', '.join(sorted(KERNELS))}")
        if self.block_size is not None and not (
                isinstance(self.block_size, int | np.integer) and self.block_size >= 1):
            raise ValueError(f"block_size: must be None or a positive integer, got "
                             f"{self.block_size!r}")
        if not (0.0 < self.density_tolerance < 1.0):
            raise ValueError(f"density_tolerance: must be in (0, 1), got {self.density_tolerance}")
        checks = {
            "hfact": (lambda v: v > 0, "> 0"),
            "tensile_eps": (lambda v: v >= 0, ">= 0"),
            "tensile_n": (lambda v: v >= 0, ">= 0"),
            "viscosity_beta": (lambda v: v >= 0, ">= 0"),
            "cleaning_sigma": (lambda v: v >= 0, ">= 0"),
            "cleaning_overclean": (lambda v: v > 0, "> 0"),
            "courant": (lambda v: (v > 0) & (v <= 1), "in (0, 1]"),
            "force_factor": (lambda v: (v > 0) & (v <= 1), "in (0, 1]"),
        }
        for name, (ok, allowed) in checks.items():
            v = _concrete(getattr(self, name))
            if v is not None and not (np.all(np.isfinite(v)) and np.all(ok(v))):
                raise ValueError(f"{name}: must be {allowed}, got {v}")
        for name in ("viscosity", "resistivity", "conductivity"):
            sw = getattr(self, name)
            if not isinstance(sw, AbstractSwitch):
                raise ValueError(f"{name}: must be a switch; allowed: {', '.join(SWITCHES)}")
            lo, hi = _concrete(sw.alpha_min), _concrete(sw.alpha_max)
            if lo is not None and hi is not None and not (0 <= lo <= hi):
                raise ValueError(
                    f"{name}.alpha_min/alpha_max: need 0 <= alpha_min <= alpha_max, got {lo}, {hi}"
                )
        if isinstance(self.eos, IdealGas):
            g = _concrete(self.eos.gamma)
            if g is not None and not g > 1.0:
                raise ValueError(f"gamma: must be > 1, got {g}")

    # -- replace ------------------------------------------------------------------------
    def parameters(self) -> dict[str, Any]:
        """Flat dict of parameter names (dotted for nested modules) to values."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "box":
                continue
            value = getattr(self, f.name)
            if isinstance(value, AbstractKernel):
                out[f.name] = _registry_name(KERNELS, value)
            elif isinstance(value, AbstractSwitch | AbstractEOS):
                reg = SWITCHES if isinstance(value, AbstractSwitch) else EOS
                out[f.name] = _registry_name(reg, value)
                for g in dataclasses.fields(value):
                    out[f"{f.name}.{g.name}"] = _to_python(getattr(value, g.name))
            elif f.name in ("neighbours", "decomposition"):
                continue
            else:
                out[f.name] = _to_python(value)
        return out

    def replace(self, **changes) -> Config:
        """A copy with parameters changed.

        Keys are field names (``hfact=1.3``), ``gamma``, dotted names of switch or EOS
        fields (``**{"viscosity.alpha_min": 0.05}``), or a registry name for ``kernel``,
        ``eos``, ``viscosity``, ``resistivity`` and ``conductivity`` (``viscosity="constant"``).
        Unknown names or out-of-range values raise ValueError naming the parameter.
        """
        new = self
        fields = {f.name for f in dataclasses.fields(self)}
        for key, value in changes.items():
            if key == "gamma":
                if not hasattr(new.eos, "gamma"):
                    raise ValueError(f"gamma: the equation of state {type(new.eos).__name__} "
                                     "has no gamma")
                key = "eos.gamma"
            if "." in key:
                head, attr = key.split(".", 1)
                sub = getattr(new, head, None) if head in fields else None
                if not isinstance(sub, eqx.Module) or attr not in {
                    f.name for f in dataclasses.fields(sub)
                }:
                    raise ValueError(f"unknown parameter {key!r}; allowed: "
                                     f"{', '.join(k for k in self.parameters() if '.' in k)}")
                new = eqx.tree_at(lambda c, h=head, a=attr: getattr(getattr(c, h), a), new,
                                  _float(value))
                continue
            if key not in fields:
                raise ValueError(
                    f"unknown parameter {key!r}; allowed: {', '.join(sorted(fields | {'gamma'}))}"
                )
            if key == "kernel":
                value = get_kernel(value)
            elif key in ("viscosity", "resistivity", "conductivity") and isinstance(value, str):
                if value not in SWITCHES:
                    raise ValueError(f"{key}: unknown switch {value!r}; allowed: "
                                     f"{', '.join(SWITCHES)}")
                value = SWITCHES[value]()
            elif key == "eos" and isinstance(value, str):
                if value not in EOS:
                    raise ValueError(f"eos: unknown {value!r}; allowed: {', '.join(EOS)}")
                value = EOS[value]()
            new = dataclasses.replace(new, **{key: value})
        new.validate()
        return new


def _registry_name(registry, obj) -> str:
    for name, cls in registry.items():
        if type(obj) is cls:
            return name
    return type(obj).__name__


def _to_python(value):
    v = _concrete(value)
    if v is None:
        return value
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v
