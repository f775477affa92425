"""The hand-off to the SPH tools people already use: sarracen DataFrames and Phantom dumps.

Needs the optional ``sarracen`` extra (``pip install "jspmhd[sarracen]"``); sarracen is
imported on first use.

* `to_sarracen(state, config)`: a `Particles` state or a run-file snapshot becomes a
  ``sarracen.SarracenDataFrame`` with the columns and parameters sarracen's ``render``,
  ``lineplot`` and interpolation need: positions ``x, y, z`` (as many as ndim), ``h``,
  ``rho``, the mass (``params["mass"]`` when equal, else an ``m`` column), ``vx, vy, vz``,
  ``Bx, By, Bz``, ``u``, ``P``, ``divB`` (snapshots), the switches ``alpha, alpha_B,
  alpha_u``; ``params`` ``hfact``, ``time``, ``gamma`` (ideal gas); ``sdf.kernel`` the
  same kernel (cubic or quintic spline; sarracen has no Wendland C4).
  `snapshot_to_sarracen(path, index)` does it for a snapshot of a run file.
* `from_sarracen(sdf)`: a DataFrame with ``x, y, z, h`` (and optionally velocities, B,
  ``u``, a mass) becomes ``(Particles, Config)``, 3D unless told otherwise: masses from
  ``m``/``mass``/``massoftype``, h as the initial guess of our h solve (so rho and h are
  consistent with our kernel and hfact), u (or an ideal-gas u from ``P``).
* `read_phantom(path)` / `write_phantom(path, state, config)`: Phantom dumps through
  sarracen's reader and writer. Phantom stores one mass per particle type, so the state's
  masses must be equal; the box bounds go into the header (``xmin`` ... ``zmax``) with
  ``jspmhd_ndim`` and ``jspmhd_periodic`` (a bit per axis) so that a jspmhd state comes back
  with its box.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._config import Config
from ._state import Box, Particles

__all__ = ["from_sarracen", "read_phantom", "snapshot_to_sarracen", "to_sarracen",
           "write_phantom"]

_AXES = ("x", "y", "z")


def _sarracen():
    try:
        import sarracen
    except ImportError as err:
        raise ImportError("jspmhd.interop needs sarracen: pip install 'jspmhd[sarracen]'"
                          f" ({err})") from None
    return sarracen


def _columns(state) -> dict[str, np.ndarray]:
    """Per-particle arrays (numpy) of a `Particles` state or a snapshot dict."""
    if isinstance(state, Particles):
        cols = {name: np.asarray(getattr(state, name))
                for name in ("x", "v", "m", "h", "rho", "alpha", "alpha_B", "alpha_u",
                             "fixed")}
        cols["B"] = np.asarray(state.B)
        cols["u"] = np.asarray(state.u)
        cols["P"] = np.asarray(state.pressure)
        return cols
    return {k: np.asarray(v) for k, v in state.items() if isinstance(v, np.ndarray | list)}


def to_sarracen(state, config: Config | None = None, *, time: float | None = None,
                kernel: str | None = None):
    """A ``sarracen.SarracenDataFrame`` of a state (see the module doc).

    Args:
        state: `Particles`, or a snapshot dict (`jspmhd.io.read_snapshot`).
        config: the run's `Config` (hfact, kernel, EOS); or None (then ``kernel`` names it).
        time: the simulation time (``params["time"]``; a snapshot's own by default).
        kernel: kernel name when ``config`` is None ("cubic" default, "quintic").

    Returns: the DataFrame, one row per particle.
    """
    sarracen = _sarracen()
    cols = _columns(state)
    x = cols["x"]
    ndim = x.shape[1]
    data: dict[str, np.ndarray] = {_AXES[d]: x[:, d] for d in range(ndim)}
    data["h"] = cols["h"]
    data["rho"] = cols["rho"]
    for name, comps in (("v", "vx vy vz"), ("B", "Bx By Bz")):
        if name in cols:
            for d, c in enumerate(comps.split()):
                data[c] = cols[name][:, d]
    for name in ("u", "P", "divB", "alpha", "alpha_B", "alpha_u"):
        if name in cols:
            data[name] = cols[name]
    m = cols["m"]
    params: dict[str, Any] = {}
    if np.all(m == m[0]):
        params["mass"] = float(m[0])
    else:
        data["m"] = m
    if config is not None:
        params["hfact"] = float(config.hfact)
        gamma = getattr(config.eos, "gamma", None)
        if gamma is not None:
            params["gamma"] = float(gamma)
        kernel = config.parameters()["kernel"]
    if time is None and isinstance(state, dict) and "time" in state:
        time = state["time"]
    if time is not None:
        params["time"] = float(time)
    sdf = sarracen.SarracenDataFrame(data, params=params)
    kernels = {"cubic": sarracen.kernels.CubicSplineKernel,
               "quintic": sarracen.kernels.QuinticSplineKernel}
    name = kernel or "cubic"
    if name not in kernels:
        raise ValueError(f"kernel: sarracen has no {name!r} kernel; allowed: "
                         f"{', '.join(kernels)}")
    sdf.kernel = kernels[name]()
    return sdf


def snapshot_to_sarracen(path, index: int = -1):
    """`to_sarracen` of snapshot ``index`` of a run file (with the run's config)."""
    from . import io as _io

    data = _io.read(path, snapshots=False)
    i = _io._index(len(data.snapshots), index, path)
    return to_sarracen(_io.read_snapshot(path, i), data.make_config(i))


def from_sarracen(sdf, *, ndim: int | None = None, box: Box | None = None,
                  config: Config | None = None, periodic: bool = False
                  ) -> tuple[Particles, Config]:
    """``(Particles, Config)`` from a sarracen DataFrame (see the module doc).

    Args:
        sdf: the DataFrame (columns x, y, z, h; optional vx, vy, vz, Bx, By, Bz, u or P, m).
        ndim: dimensions (default: ``params["jspmhd_ndim"]``, else 3).
        box: the `Box` (default: from ``xmin`` ... ``zmax`` in ``params`` (periodic per
            ``jspmhd_periodic`` or ``periodic``), else the particles' extent plus four
            smoothing lengths, open).
        config: base `Config` (its box is replaced); default ``Config`` with the dump's
            ``hfact`` and an ideal gas of its ``gamma``.
        periodic: whether header bounds are periodic when the dump does not say.

    Returns: (particles, config) with h and rho solved by `jspmhd.make_particles`.
    """
    from .eos import IdealGas
    from .setup import make_particles

    params = dict(getattr(sdf, "params", None) or {})
    ndim = int(ndim or params.get("jspmhd_ndim", 3))
    if ndim not in (1, 2, 3):
        raise ValueError(f"ndim: must be 1, 2 or 3, got {ndim}")
    col = lambda name: np.asarray(sdf[name], dtype=float)  # noqa: E731
    missing = [c for c in (*_AXES[:ndim], "h") if c not in sdf.columns]
    if missing:
        raise ValueError(f"from_sarracen: the DataFrame lacks the column(s) {missing}")
    x = np.stack([col(a) for a in _AXES[:ndim]], axis=-1)
    n = x.shape[0]
    h = col("h")
    if "m" in sdf.columns:
        m = col("m")
    elif "mass" in params or "massoftype" in params:
        m = np.full(n, float(params.get("mass", params.get("massoftype"))))
    else:
        raise ValueError("from_sarracen: no mass (an 'm' column, or params 'mass' / "
                         "'massoftype')")
    vec = lambda names: np.stack(  # noqa: E731
        [col(c) if c in sdf.columns else np.zeros(n) for c in names], axis=-1)
    v, B = vec(("vx", "vy", "vz")), vec(("Bx", "By", "Bz"))
    if box is None:
        bounds = [(params.get(f"{a}min"), params.get(f"{a}max")) for a in _AXES[:ndim]]
        if all(lo is not None and hi is not None and hi > lo for lo, hi in bounds):
            bits = params.get("jspmhd_periodic")
            flags = tuple(bool(int(bits) >> d & 1) if bits is not None else periodic
                          for d in range(ndim))
            box = Box([float(lo) for lo, _ in bounds], [float(hi) for _, hi in bounds],
                      periodic=flags)
        else:
            pad = 4.0 * float(np.max(h))
            box = Box(x.min(axis=0) - pad, x.max(axis=0) + pad, periodic=False)
    if config is None:
        config = Config(box=box, hfact=float(params.get("hfact", 1.2)),
                        eos=IdealGas(float(params.get("gamma", 5.0 / 3.0))))
    else:
        config = config.replace(box=box)
    if "u" in sdf.columns:
        energy = {"u": col("u")}
    elif "P" in sdf.columns:
        energy = {"P": col("P")}
    else:
        raise ValueError("from_sarracen: no thermal state (a 'u' or 'P' column)")
    return make_particles(config, x, m, v=v, B=B, h=h, **energy)


def read_phantom(path, **kwargs) -> tuple[Particles, Config]:
    """A Phantom dump as ``(Particles, Config)`` (``sarracen.read_phantom`` then
    `from_sarracen`; keyword arguments go to the latter). Gas particles only."""
    sdf = _sarracen().read_phantom(str(path))
    if isinstance(sdf, list | tuple):  # (gas, sinks)
        sdf = sdf[0]
    if "itype" in sdf.columns:
        sdf = sdf[sdf["itype"] == 1]
    return from_sarracen(sdf, **kwargs)


def write_phantom(path, state, config: Config, *, time: float | None = None) -> None:
    """Write a state as a Phantom dump that sarracen (and Phantom) read: x, y, z (zeros beyond
    ndim), h, vx, vy, vz, Bx, By, Bz, u; header ``massoftype``, ``hfact``, ``gamma``,
    ``time``, the box bounds, ``jspmhd_ndim`` and ``jspmhd_periodic``.

    Raises ValueError if the masses are not all equal (Phantom holds one mass per type).
    """
    sarracen = _sarracen()
    cols = _columns(state)
    x = cols["x"]
    n, ndim = x.shape
    m = cols["m"]
    if not np.all(m == m[0]):
        raise ValueError("write_phantom: Phantom dumps hold one mass per particle type; "
                         "these particles' masses differ")
    data = {a: (x[:, d] if d < ndim else np.zeros(n)) for d, a in enumerate(_AXES)}
    data["h"] = cols["h"]
    for name, comps in (("v", "vx vy vz"), ("B", "Bx By Bz")):
        for d, c in enumerate(comps.split()):
            data[c] = np.ascontiguousarray(cols[name][:, d])
    data["u"] = cols["u"]
    lower = np.asarray(config.box.lower, dtype=float)
    upper = np.asarray(config.box.upper, dtype=float)
    params: dict[str, Any] = {"massoftype": float(m[0]), "hfact": float(config.hfact),
                              "jspmhd_ndim": int(ndim),
                              "jspmhd_periodic": int(sum(1 << d for d, p in
                                                         enumerate(config.box.periodic) if p))}
    gamma = getattr(config.eos, "gamma", None)
    if gamma is not None:
        params["gamma"] = float(gamma)
    if time is None and isinstance(state, dict) and "time" in state:
        time = state["time"]
    params["time"] = float(time or 0.0)
    for d in range(ndim):
        params[f"{_AXES[d]}min"] = float(lower[d])
        params[f"{_AXES[d]}max"] = float(upper[d])
    import warnings

    with warnings.catch_warnings():  # code units: Phantom's defaults are ours (mu0 = 1)
        warnings.filterwarnings("ignore", message=".*units.*")
        sarracen.write_phantom(str(path), sarracen.SarracenDataFrame(data, params=params))
