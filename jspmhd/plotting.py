"""Figures of particle states (matplotlib, imported lazily with the Agg backend).

`plot_map` draws a rendered 2D field (`jspmhd.render.render_grid`), `plot_profiles` 1D
fields against x (particles as points, optionally with an exact solution as lines),
`plot_snapshot` picks the right one for a snapshot of a run file (overlaying the exact
Riemann solution of a 1D shock tube, `exact_profiles`), and `plot_diagnostics` draws the
run's time series (energies, div B error).
"""

from __future__ import annotations

import numpy as np

from ._state import Box
from .render import field_values, render_grid

__all__ = ["exact_profiles", "plot_diagnostics", "plot_map", "plot_profiles", "plot_snapshot",
           "PROFILE_FIELDS"]

#: fields drawn by `plot_snapshot` for 1D runs
PROFILE_FIELDS = ("rho", "P", "vx", "vy", "By", "u")
#: added to the 1D profiles of a run whose Riemann problem has vz or Bz (non-coplanar tubes)
PROFILE_FIELDS_3C = ("vz", "Bz")


def _pyplot():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "ps", "cairo"):
        try:
            matplotlib.use("Agg", force=True)
        except Exception:  # noqa: BLE001 - keep the current backend if it cannot switch
            pass
    import matplotlib.pyplot as plt

    return plt


def plot_map(
    particles_or_x,
    m=None,
    rho=None,
    h=None,
    field="rho",
    box: Box | None = None,
    *,
    nx: int = 256,
    kernel=None,
    title: str | None = None,
    cmap: str = "viridis",
    ax=None,
    out=None,
):
    """Image of a 2D field rendered on an nx-wide grid.

    Args:
        particles_or_x, m, rho, h, field, box, nx, kernel: as `jspmhd.render.render_grid`.
        title: axes title (default the field name).
        cmap: matplotlib colour map.
        ax: axes to draw into (default: a new figure).
        out: if given, save the figure there (PNG) and close it.

    Returns: the matplotlib Figure.
    """
    plt = _pyplot()
    image, extent = render_grid(particles_or_x, m, rho, h, field, box, nx, kernel=kernel)
    if ax is None:
        fig, ax = plt.subplots(figsize=(6, 5))
    else:
        fig = ax.figure
    im = ax.imshow(np.asarray(image), origin="lower", extent=extent, cmap=cmap,
                   interpolation="nearest")
    fig.colorbar(im, ax=ax)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title if title is not None else (field if isinstance(field, str) else ""))
    if out is not None:
        fig.savefig(out, dpi=120, bbox_inches="tight")
        plt.close(fig)
    return fig


def plot_profiles(x, fields: dict, *, exact: dict | None = None, fixed=None,
                  title: str | None = None, out=None):
    """1D profiles: every field against x, one panel each.

    Args:
        x: positions (N,) (or (N, 1)).
        fields: dict name -> values (N,).
        exact: optional dict name -> (x_exact, values) drawn as lines.
        fixed: optional (N,) bool mask of boundary particles (drawn in grey).
        title: figure title.
        out: if given, save the figure there (PNG) and close it.

    Returns: the matplotlib Figure.
    """
    plt = _pyplot()
    x = np.asarray(x).reshape(-1)
    n = max(len(fields), 1)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    order = np.argsort(x)
    fixed = np.zeros(len(x), bool) if fixed is None else np.asarray(fixed, bool).reshape(-1)
    free, bound = order[~fixed[order]], order[fixed[order]]
    for ax, (name, values) in zip(axes.flat, fields.items()):
        values = np.asarray(values).reshape(-1)
        ax.plot(x[free], values[free], ".", ms=2.5, label="SPMHD")
        if len(bound):
            ax.plot(x[bound], values[bound], ".", ms=2.5, color="0.6", label="fixed")
        if exact and name in exact:
            xe, ye = exact[name]
            ax.plot(np.asarray(xe), np.asarray(ye), "-", lw=1.0, color="k", label="exact")
            ax.legend(fontsize=7)
        ax.set_xlabel("x")
        ax.set_ylabel(name)
    for ax in list(axes.flat)[len(fields):]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if out is not None:
        fig.savefig(out, dpi=120, bbox_inches="tight")
        plt.close(fig)
    return fig


def exact_profiles(riemann: dict, x, t: float, names=PROFILE_FIELDS, n: int = 2000) -> dict:
    """The exact solution (`jspmhd.exact.mhd_riemann`) of a stored Riemann problem, sampled on
    ``n`` points spanning ``x``, as ``plot_profiles``'s ``exact`` argument.

    Args:
        riemann: dict with ``left``, ``right`` (rho, P, vx, vy, vz, Bx, By, Bz), ``gamma``,
            ``x0`` (the run file's ``riemann`` attribute, see `jspmhd.problems.ProblemSpec`).
        x: the particle positions (their range is sampled).
        t: the time.
        names: fields wanted (those of `PROFILE_FIELDS` the solution has: u from P/rho).

    Returns: dict name -> (x_exact (n,), values (n,)); empty if the solver does not cover
    the case (e.g. switch-on/off waves).
    """
    from .exact import mhd_riemann

    x = np.asarray(x, dtype=float).reshape(-1)
    xe = np.linspace(x.min(), x.max(), n)
    gamma = float(riemann["gamma"])
    try:
        sol = mhd_riemann(riemann["left"], riemann["right"], gamma, xe, float(t),
                          x0=float(riemann.get("x0", 0.0)))
    except (ValueError, NotImplementedError):
        return {}
    sol["u"] = sol["P"] / ((gamma - 1.0) * sol["rho"])
    return {name: (xe, sol[name]) for name in names if name in sol}


def plot_diagnostics(path, out=None):
    """The diagnostics time series of a run file: the energies (kinetic, thermal, magnetic,
    total), the relative change of the total energy, and the div B error (mean and max of
    h |div B| / |B|).

    Args:
        path: the run file (or the journal of an unfinished run).
        out: PNG path (default: the file name with ``_diagnostics.png``).

    Returns: the path of the PNG written.
    """
    from . import io as _io

    plt = _pyplot()
    data = _io.read(path, snapshots=False)
    d = data.diagnostics
    if "time" not in d or not len(d["time"]):
        raise ValueError(f"{path}: the run has no diagnostics rows to plot")
    out = str(out) if out is not None else str(path).rsplit(".", 1)[0] + "_diagnostics.png"
    t = d["time"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for key in ("kinetic_energy", "thermal_energy", "magnetic_energy", "cleaning_energy",
                "total_energy"):
        if key in d and (key != "cleaning_energy" or np.any(d[key] != 0)):
            axes[0].plot(t, d[key], label=key.replace("_energy", ""))
    axes[0].set_ylabel("energy")
    axes[0].legend(fontsize=7)
    if "total_energy" in d and d["total_energy"][0] != 0:
        e = d["total_energy"]
        axes[1].plot(t, (e - e[0]) / abs(e[0]), color="k")
    axes[1].set_ylabel("(E - E0) / |E0|")
    for key in ("divB_mean", "divB_max"):
        if key in d:
            axes[2].semilogy(t, np.maximum(d[key], 1e-300), label=key)
    axes[2].set_ylabel("h |div B| / |B|")
    axes[2].legend(fontsize=7)
    for ax in axes:
        ax.set_xlabel("t")
    fig.suptitle(f"{data.attrs.get('problem') or 'run'}: diagnostics")
    fig.tight_layout()
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return out


def plot_snapshot(path, snapshot: int = -1, field: str | None = None, out=None, *,
                  nx: int = 256, exact: dict | bool | None = None):
    """Plot snapshot ``snapshot`` of a run file: a density (or ``field``) map in 2D, profiles
    of rho, P, vx, vy, By, u (and vz, Bz where the recorded Riemann problem has them) or
    ``field`` only in 1D.

    Args:
        path: the HDF5 run file.
        snapshot: snapshot index (negative counts from the end).
        field: field name (`jspmhd.render.FIELDS`); default rho (2D) / the standard set (1D).
        out: PNG path (default: the file name with ``.png``).
        nx: map resolution (2D).
        exact: 1D only, exact-solution curves as in `plot_profiles`; None (default): the
            exact Riemann solution when the file records its problem (shock tubes run from
            the CLI) and `jspmhd.exact` covers it; False: none.

    Returns: the path of the PNG written.
    """
    from . import io as _io

    data = _io.read(path, snapshots=False)
    s = _io.read_snapshot(path, snapshot)
    out = str(out) if out is not None else str(path).rsplit(".", 1)[0] + ".png"
    cfg = data.config
    ndim = int(data.attrs.get("ndim", np.asarray(s["x"]).shape[1]))
    title = f"{data.attrs.get('problem') or 'run'}  t = {s['time']:.4g}"
    if ndim == 1:
        riemann = data.attrs.get("riemann")
        names = (field,) if field else PROFILE_FIELDS
        if not field and isinstance(riemann, dict) and any(
                state[i] != 0.0 for state in (riemann["left"], riemann["right"]) for i in (4, 7)):
            names = names + PROFILE_FIELDS_3C  # vz, Bz: entries 4, 7 of (rho, P, ..., Bz)
        fields = {name: np.asarray(field_values(s, name)) for name in names}
        if exact is None and isinstance(riemann, dict):
            exact = exact_profiles(data.attrs["riemann"], np.asarray(s["x"])[:, 0],
                                   s["time"], names)
        exact = exact or None
        plot_profiles(np.asarray(s["x"])[:, 0], fields, exact=exact, fixed=s.get("fixed"),
                      title=title, out=out)
    elif ndim == 2:
        box = None
        if "box" in cfg:
            b = cfg["box"]
            box = Box(b["lower"], b["upper"], periodic=tuple(b["periodic"]))
        name = field or "rho"
        plot_map(s, field=name, box=box, nx=nx, kernel=cfg.get("kernel"),
                 title=f"{name}   {title}", out=out)
    else:
        raise ValueError(f"plot: {ndim}D snapshots are not supported (1D and 2D only)")
    return out
