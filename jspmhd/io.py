"""HDF5 output of runs (h5py): one file per run, flushed after every snapshot.

Layout::

    /                      attrs: jspmhd_version, problem, ndim, n_particles, dtype,
                                  energy_variable, config (JSON), t_end, integrator,
                                  output_every, output_times, problem_parameters, ...
    /snapshots/000000      attrs: time, step, neighbours (JSON capacity)
        x (N, ndim), v (N, 3), B (N, 3), m, rho, u, P, h, divB (N,)
        Brho (N, 3), energy, alpha, alpha_B, alpha_u (N,), fixed (N,) bool   (restart)
        rates/ dvdt (N, 3), dBrhodt (N, 3), denergydt, dalphadt, dalphaBdt, dalphaudt (N,),
               dt ()                                      (the carried derivative: restart)
    /diagnostics           one resizable dataset per time series (time, step, dt, dt_max,
                           energies, momentum (n, 3), ...), appended after every snapshot

The root ``config`` attribute is ``Config.parameters()`` plus ``box`` ({lower, upper,
periodic}) and ``neighbours`` (the capacity at the start; every snapshot stores the one in
use). JSON-valued attributes (dicts, lists, None) are stored as JSON strings and decoded by
`read`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

import h5py
import jax.numpy as jnp
import numpy as np

from ._config import Config
from ._state import Box, Particles, astype

__all__ = [
    "RunData",
    "Writer",
    "config_from_dict",
    "config_to_dict",
    "load_particles",
    "load_restart",
    "read",
    "read_snapshot",
    "truncate_copy",
]

_RATES = ("dvdt", "dBrhodt", "denergydt", "dalphadt", "dalphaBdt", "dalphaudt")
_STATE = ("x", "v", "m", "Brho", "energy", "h", "rho", "alpha", "alpha_B", "alpha_u", "fixed")


def _capacity_to_dict(cap) -> dict | None:
    if cap is None:
        return None
    out = {}
    for f in dataclasses.fields(cap):
        value = getattr(cap, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def _capacity_from_dict(d):
    if d is None:
        return None
    from .neighbours import NeighbourCapacity

    return NeighbourCapacity(**d)


def config_to_dict(config: Config) -> dict[str, Any]:
    """JSON-serialisable description of a config: ``parameters()`` + box + neighbours."""
    d = dict(config.parameters())
    d["box"] = dict(lower=np.asarray(config.box.lower, dtype=float).tolist(),
                    upper=np.asarray(config.box.upper, dtype=float).tolist(),
                    periodic=list(config.box.periodic))
    d["neighbours"] = _capacity_to_dict(config.neighbours)
    return d


def config_from_dict(d: dict[str, Any], *, dtype=None) -> Config:
    """Rebuild a `Config` from `config_to_dict`'s output (ValueError if it cannot be).

    Args:
        d: the dict; dtype: optional float dtype of the leaves (e.g. ``jnp.float32``).
    """
    d = dict(d)
    box = d.pop("box")
    capacity = _capacity_from_dict(d.pop("neighbours", None))
    config = Config(box=Box(box["lower"], box["upper"], periodic=tuple(box["periodic"])))
    config = config.replace(**d)
    if capacity is not None:
        config = config.replace(neighbours=capacity)
    if dtype is not None:
        config = astype(config, dtype)
    return config


def _encode(value):
    if isinstance(value, dict | list | tuple) or value is None:
        return json.dumps(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def _decode(value):
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str) and (value[:1] in "{[" or value == "null"):
        try:
            return json.loads(value)
        except ValueError:
            return value
    if isinstance(value, np.generic):
        return value.item()
    return value


def _version() -> str:
    from . import __version__

    return __version__


class Writer:
    """Writes one run's HDF5 file (see the module doc); every write is flushed.

    Args:
        path: file path (created or overwritten; with ``append`` opened for appending).
        config: the run's `Config` (stored in the root ``config`` attribute).
        problem: problem name (root attribute).
        attrs: extra root attributes (JSON-encoded if dicts, lists or None).
        append: continue an existing file (restart): its root attributes are kept, except
            those given in ``attrs``.
    """

    def __init__(self, path, *, config: Config, problem: str | None = None,
                 attrs: dict | None = None, append: bool = False):
        self.path = str(path)
        self.file = h5py.File(self.path, "a" if append else "w")
        a = self.file.attrs
        if not append:
            a["jspmhd_version"] = _version()
            a["problem"] = problem or ""
            a["ndim"] = config.ndim
            a["energy_variable"] = config.energy_variable
            a["config"] = json.dumps(config_to_dict(config))
        for key, value in (attrs or {}).items():
            a[key] = _encode(value)
        self.file.require_group("snapshots")
        self.file.require_group("diagnostics")
        self.file.flush()

    @property
    def n_snapshots(self) -> int:
        return len(self.file["snapshots"]) if self.file.id.valid else 0

    def write_snapshot(self, particles: Particles, *, time: float, step: int,
                       config: Config | None = None, div_B=None, rates=None) -> int:
        """Append a snapshot; returns its index.

        Args:
            particles: the state (its cache h, rho, pressure is what is written).
            time, step: simulation time and step number.
            config: the config in use (its neighbour capacity is stored; restart needs it).
            div_B: per-particle SPH div B (N,) of the last evaluation (optional).
            rates: the carried `jspmhd.integrate.Rates` (optional; restart needs them).
        """
        f = self.file
        if "ndim" in f.attrs and "n_particles" not in f.attrs:
            f.attrs["n_particles"] = particles.n
            f.attrs["dtype"] = str(np.asarray(particles.x).dtype)
        index = self.n_snapshots
        g = f["snapshots"].create_group(f"{index:06d}")
        g.attrs["time"] = float(time)
        g.attrs["step"] = int(step)
        if config is not None:
            g.attrs["neighbours"] = json.dumps(_capacity_to_dict(config.neighbours))
        data = {name: getattr(particles, name) for name in _STATE}
        data.update(B=particles.B, u=particles.u, P=particles.pressure)
        if div_B is not None:
            data["divB"] = div_B
        for name, value in data.items():
            g.create_dataset(name, data=np.asarray(value))
        if rates is not None:
            r = g.create_group("rates")
            for name in _RATES:
                r.create_dataset(name, data=np.asarray(getattr(rates, name)))
            r.create_dataset("dt", data=np.asarray(rates.dt))
        f.flush()
        return index

    def append_diagnostics(self, rows: dict[str, np.ndarray]) -> None:
        """Append rows (dict of arrays with a common leading length) to /diagnostics."""
        g = self.file["diagnostics"]
        for key, value in rows.items():
            value = np.asarray(value)
            if key not in g:
                g.create_dataset(key, data=value, maxshape=(None,) + value.shape[1:],
                                 chunks=(1024,) + value.shape[1:])
            else:
                ds = g[key]
                n = ds.shape[0]
                ds.resize(n + value.shape[0], axis=0)
                ds[n:] = value
        self.file.flush()

    def close(self) -> None:
        if self.file.id.valid:
            self.file.flush()
            self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclasses.dataclass
class RunData:
    """The contents of a run file (`read`).

    Attributes:
        path: the file.
        attrs: root attributes (JSON ones decoded; ``config`` is a dict).
        snapshots: list of dicts, one per snapshot: ``time``, ``step``, ``neighbours``, the
            datasets (x, v, B, m, rho, u, P, h, divB, Brho, energy, alpha, alpha_B, alpha_u,
            fixed) and ``rates`` (dict) if stored; only time/step if read without arrays.
        diagnostics: dict of numpy arrays (time series).
    """

    path: str
    attrs: dict[str, Any]
    snapshots: list[dict[str, Any]]
    diagnostics: dict[str, np.ndarray]

    @property
    def times(self) -> np.ndarray:
        """Snapshot times (n_snapshots,)."""
        return np.asarray([s["time"] for s in self.snapshots], dtype=float)

    @property
    def config(self) -> dict[str, Any]:
        return self.attrs.get("config") or {}

    def make_config(self, index: int = -1) -> Config | None:
        """The `Config` rebuilt from the stored JSON (with the neighbour capacity of snapshot
        ``index``), or None if it cannot be rebuilt (e.g. an unregistered EOS)."""
        d = dict(self.config)
        if self.snapshots and self.snapshots[index].get("neighbours") is not None:
            d["neighbours"] = self.snapshots[index]["neighbours"]
        try:
            return config_from_dict(d, dtype=_dtype(self.attrs))
        except (ValueError, KeyError, TypeError):
            return None


def _dtype(attrs):
    name = attrs.get("dtype")
    return None if name in (None, "float64") else jnp.dtype(name)


def _snapshot(g: h5py.Group, arrays: bool) -> dict[str, Any]:
    s: dict[str, Any] = {"time": float(g.attrs["time"]), "step": int(g.attrs["step"]),
                         "neighbours": _decode(g.attrs.get("neighbours", "null"))}
    if arrays:
        for name, ds in g.items():
            if isinstance(ds, h5py.Dataset):
                s[name] = ds[()]
        if "rates" in g:
            s["rates"] = {name: ds[()] for name, ds in g["rates"].items()}
    return s


def _open(path) -> h5py.File:
    path = str(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path}: not a readable HDF5 file ({err})") from None


def read(path, *, snapshots: bool = True) -> RunData:
    """Read a run file.

    Args:
        path: the HDF5 file.
        snapshots: load the snapshot arrays (False: only their time and step).

    Returns: `RunData` (attrs, snapshots, diagnostics).
    Raises: FileNotFoundError, or ValueError if it is not a jspmhd run file.
    """
    with _open(path) as f:
        if "snapshots" not in f or "jspmhd_version" not in f.attrs:
            raise ValueError(f"{path}: not a jspmhd run file (no /snapshots group)")
        attrs = {k: _decode(v) for k, v in f.attrs.items()}
        snaps = [_snapshot(f["snapshots"][k], snapshots) for k in sorted(f["snapshots"])]
        diag = {k: ds[()] for k, ds in f.get("diagnostics", {}).items()}
    return RunData(path=str(path), attrs=attrs, snapshots=snaps, diagnostics=diag)


def _particles(s: dict, energy_variable: str) -> Particles:
    return Particles(
        x=jnp.asarray(s["x"]), v=jnp.asarray(s["v"]), m=jnp.asarray(s["m"]),
        Brho=jnp.asarray(s["Brho"]), energy=jnp.asarray(s["energy"]), h=jnp.asarray(s["h"]),
        rho=jnp.asarray(s["rho"]), alpha=jnp.asarray(s["alpha"]),
        alpha_B=jnp.asarray(s["alpha_B"]), alpha_u=jnp.asarray(s["alpha_u"]),
        pressure=jnp.asarray(s["P"]), fixed=jnp.asarray(s["fixed"], bool),
        energy_variable=energy_variable,
    )


def _index(n: int, index: int, path) -> int:
    if n == 0:
        raise ValueError(f"{path}: the file holds no snapshots")
    if not -n <= index < n:
        raise ValueError(f"--snapshot: index {index} out of range; the file has {n} "
                         f"snapshots (0 to {n - 1})")
    return index % n


def read_snapshot(path, index: int = -1) -> dict[str, Any]:
    """One snapshot of a run file with its arrays (a dict as in `RunData.snapshots`)."""
    with _open(path) as f:
        if "snapshots" not in f:
            raise ValueError(f"{path}: not a jspmhd run file (no /snapshots group)")
        names = sorted(f["snapshots"])
        return _snapshot(f["snapshots"][names[_index(len(names), index, path)]], True)


def load_particles(path, index: int = -1) -> tuple[Particles, Config | None]:
    """The `Particles` of snapshot ``index`` (default the last) and the run's `Config` (None
    if it cannot be rebuilt from the stored JSON)."""
    data = read(path, snapshots=False)
    i = _index(len(data.snapshots), index, path)
    particles = _particles(read_snapshot(path, i), data.attrs.get("energy_variable", "total"))
    return particles, data.make_config(i)


def load_restart(path, index: int = -1) -> dict[str, Any]:
    """Everything a restart needs from snapshot ``index``.

    Returns: dict with particles, config (or None), rates (`jspmhd.integrate.Rates`), time,
    step, div_B, index (non-negative) and attrs (root attributes).
    """
    from .integrate import Rates

    data = read(path, snapshots=False)
    i = _index(len(data.snapshots), index, path)
    s = read_snapshot(path, i)
    if "rates" not in s:
        raise ValueError(f"{path}: snapshot {i} has no stored rates; cannot restart from it")
    rates = Rates(**{k: jnp.asarray(s["rates"][k]) for k in (*_RATES, "dt")})
    return dict(
        particles=_particles(s, data.attrs.get("energy_variable", "total")),
        config=data.make_config(i), rates=rates, time=s["time"], step=s["step"],
        div_B=jnp.asarray(s.get("divB", np.zeros(len(s["m"])))), index=i, attrs=data.attrs,
    )


def truncate_copy(src, dst, index: int) -> None:
    """Make ``dst`` a copy of run file ``src`` that ends at snapshot ``index``: later
    snapshots and the diagnostics rows after that snapshot's step are removed (in place if
    ``dst`` is ``src``)."""
    if Path(src).resolve() != Path(dst).resolve():
        shutil.copyfile(src, dst)
    with h5py.File(str(dst), "a") as f:
        snaps = f["snapshots"]
        names = sorted(snaps)
        step = int(snaps[names[index]].attrs["step"])
        for name in names[index + 1:]:
            del snaps[name]
        diag = f["diagnostics"]
        if "step" in diag:
            keep = int(np.sum(diag["step"][()] <= step))
            for ds in diag.values():
                ds.resize(keep, axis=0)
        f.flush()
