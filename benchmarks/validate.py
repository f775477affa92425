"""Validation figures of jspmhd against the targets of the project, printed as one table.

    python benchmarks/validate.py                 # everything (tens of minutes on a CPU)
    python benchmarks/validate.py --quick         # reduced sizes (a few minutes)
    python benchmarks/validate.py --only brio-wu,linear-waves

Sections:
  brio-wu       L1 errors of rho, P, vx, vy, By over |x| < 0.45 at t = 0.1 at the paper's
                resolution (left spacing 0.0007) and two doublings; targets: below ndspmhd's
                (0.0075, 0.0116, 0.0266, 0.0383, 0.0193) at the default resolution, and falling.
  linear-waves  fast / slow / Alfven waves in 1D, dissipation off (Config.ideal()), L1 error
                after one period at 32, 64, 128, 256 particles per wavelength; target: >= 3.5x
                decrease per doubling.
  cp-alfven     circularly polarised Alfven wave (Toth 2000), dissipation off, L1 error of
                B_perp after one period at 8, 16, 32 particles per wavelength: 1D, 2D (cubic
                spline and quintic), 3D (cubic and quintic; left out with --quick, which stops
                at 16);
                targets: >= 3.5x per doubling in 1D/2D, >= 3x in 3D.
  blast-wave    closest neighbour pair / h (target > 0.2) and the density-peak radius along and
                across the field (grid solution 0.299 and 0.314; target within 1.5%).
  orszag-tang   relative total-energy error at t = 0.5 (target <= 1e-3), the density extrema
                (grid solution rho in [0.0845, 0.4956]) and the mean divergence error
                h |div B| / |B| at t = 0.5; the density L1 against the grid solution needs
                that solution, which is not shipped.
  cleaning      divergence cleaning (Config.cleaning = "hyperbolic") against none: Orszag-Tang
                energy error, density extrema and mean h |div B| / |B| at t = 0.5 (target: the
                error >= 5x lower with cleaning), and the field loop's magnetic energy after
                two crossings (t = 2) relative to the initial one.
The 2D problems run with `jspmhd.problems.MHD_DEFAULTS` (Borve correction, shear resistive
signal, R off) unless --paper-scheme is given (eps = 0.8, n = 5, no Borve term).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

import jspmhd
from jspmhd.cli import _parse_value
from jspmhd.exact import mhd_riemann
from jspmhd.problems import (
    blast_wave,
    brio_wu,
    cp_alfven,
    cp_alfven_error,
    field_loop,
    linear_wave,
    linear_wave_period,
    orszag_tang,
)
from jspmhd.problems.brio_wu import BRIO_WU_GAMMA, BRIO_WU_LEFT, BRIO_WU_RESOLUTION, BRIO_WU_RIGHT
from jspmhd.simulation import run
from jspmhd.validation import (
    closest_pair,
    energy_error,
    l1_error_1d,
    linear_wave_error,
    shock_radius,
)

NDSPMHD_BRIO_WU = {"rho": 0.0075, "P": 0.0116, "vx": 0.0266, "vy": 0.0383, "By": 0.0193}
ROWS: list[tuple[str, str, str, str, str]] = []


def row(test, quantity, value, target="", ok=None):
    mark = "" if ok is None else ("yes" if ok else "NO")
    ROWS.append((test, quantity, value, target, mark))
    print(f"  {test:<14} {quantity:<34} {value:>14} {target:>18} {mark:>4}", flush=True)


def _run(particles, config, t_end):
    final, diag = run(particles, config, t_end, progress=False, log=None)
    return final, diag


def brio_wu_section(quick):
    exact = lambda x: mhd_riemann(BRIO_WU_LEFT, BRIO_WU_RIGHT, BRIO_WU_GAMMA, x, 0.1)  # noqa: E731
    factors = (0.25, 0.5, 1.0) if quick else (1.0, 2.0, 4.0)
    previous = None
    for f in factors:
        start = time.perf_counter()
        p, c = brio_wu(BRIO_WU_RESOLUTION * f)
        final, diag = _run(p, c, 0.1)
        err = l1_error_1d(final, exact)
        wall = time.perf_counter() - start
        label = f"dx = {0.0007 / f:.6f} ({int(np.sum(~np.asarray(p.fixed)))} free)"
        for k, v in err.items():
            if f == 1.0:
                ok = v < NDSPMHD_BRIO_WU[k]
                target = f"< {NDSPMHD_BRIO_WU[k]} (ndspmhd)"
            elif previous is not None:
                ok = v < previous[k]
                target = f"< {previous[k]:.4f} (coarser)"
            else:
                ok, target = None, ""
            row("brio-wu", f"L1 {k}, {label}", f"{v:.4f}", target, ok)
        row("brio-wu", f"steps / wall time, {label}", f"{len(diag['time']) - 1} / {wall:.0f} s")
        previous = err


def linear_wave_section(quick):
    resolutions = (16, 32, 64) if quick else (32, 64, 128, 256)
    base = jspmhd.Config(box=jspmhd.Box([0.0], [1.0])).ideal()
    for kind in ("fast", "slow", "alfven"):
        prev = None
        for n in resolutions:
            p, c = linear_wave(kind, resolution=n, config=base)
            try:
                final, _ = _run(p, c, linear_wave_period(kind))
                err = linear_wave_error(final, p, 5.0 / 3.0)
            except Exception as exc:  # noqa: BLE001 - report a blown-up run as such
                err = math.nan
                print(f"    ({kind}, {n}: {type(exc).__name__}: {exc})", file=sys.stderr)
            if not np.isfinite(err) or err > 1e-2:
                row("linear-wave", f"{kind}, N = {n}", "unstable" if np.isfinite(err) else "failed",
                    ">= 3.5x per doubling", False)
                prev = None
                continue
            if prev is None:
                row("linear-wave", f"{kind}, N = {n}", f"{err:.3e}")
            else:
                ratio = prev / err
                row("linear-wave", f"{kind}, N = {n} (ratio {ratio:.2f})", f"{err:.3e}",
                    ">= 3.5x per doubling", ratio >= 3.5)
            prev = err


def cp_alfven_section(quick):
    resolutions = (8, 16) if quick else (8, 16, 32)
    base = jspmhd.Config(box=jspmhd.Box([0.0], [1.0])).ideal()
    cases = [(1, "cubic", 3.5), (2, "cubic", 3.5), (2, "quintic", 3.5)]
    if not quick:
        cases += [(3, "cubic", 3.0), (3, "quintic", 3.0)]
    for ndim, kernel, target in cases:
        prev = None
        for n in resolutions:
            start = time.perf_counter()
            p, c = cp_alfven(n, ndim=ndim, config=base, kernel=kernel)
            final, _ = _run(p, c, 1.0)
            err = cp_alfven_error(final, 1.0)["B_perp"]
            label = f"{ndim}D {kernel}, N = {n}"
            wall = f"{time.perf_counter() - start:.0f} s"
            if prev is None:
                row("cp-alfven", f"{label} ({wall})", f"{err:.3e}")
            else:
                ratio = prev / err
                row("cp-alfven", f"{label} (ratio {ratio:.2f}, {wall})", f"{err:.3e}",
                    f">= {target}x per doubling", ratio >= target)
            prev = err


PAPER_SCHEME = {"tensile_eps": 0.8, "tensile_n": 5.0, "borve_correction": False,
                "resistivity_signal": "fast"}
SCHEME: dict = {}


def blast_wave_section(quick):
    n = 50 if quick else 100
    start = time.perf_counter()
    p, c = blast_wave(n, **SCHEME)
    final, diag = _run(p, c, 0.02)
    wall = time.perf_counter() - start
    pair = closest_pair(final, c)
    radii = shock_radius(final, c)
    row("blast-wave", f"closest pair / h ({n}^2)", f"{pair:.3f}", "> 0.2", pair > 0.2)
    for key, ref in (("along", 0.299), ("across", 0.314)):
        off = radii[key] / ref - 1
        row("blast-wave", f"peak radius {key} the field", f"{radii[key]:.4f} ({off:+.1%})",
            f"{ref} +- 1.5%", abs(off) <= 0.015)
    dE = energy_error(diag)
    row("blast-wave", "relative total-energy error", f"{dE:.2e}")
    row("blast-wave", "steps / wall time", f"{len(diag['time']) - 1} / {wall:.0f} s",
        "ndspmhd 152 / 9.3 s")


def _orszag_tang_figures(final, diag, c):
    rho = np.asarray(final.rho)
    return dict(dE=energy_error(diag), rho_min=float(rho.min()), rho_max=float(rho.max()),
                divB=float(diag["divB_mean"][-1]), pair=closest_pair(final, c))


def orszag_tang_section(quick, tensile_energy):
    n = 64 if quick else 128
    start = time.perf_counter()
    changes = dict(SCHEME)
    if tensile_energy is not None:
        changes["tensile_energy"] = tensile_energy
    p, c = orszag_tang(n, **changes)
    final, diag = _run(p, c, 0.5)
    wall = time.perf_counter() - start
    dE = energy_error(diag)
    scheme = (f"Borve, its work in {'u' if c.borve_energy == 'conservative' else 'e'}"
              if c.borve_correction else f"no Borve, R eps {float(c.tensile_eps):g}")
    label = f"({n}^2, {scheme}, cleaning {c.cleaning})"
    row("orszag-tang", f"total-energy error {label}", f"{dE:.2e}", "<= 1e-3", dE <= 1e-3)
    rho = np.asarray(final.rho)
    row("orszag-tang", "rho min", f"{rho.min():.4f}", "grid 0.0845")
    row("orszag-tang", "rho max", f"{rho.max():.4f}", "grid 0.4956")
    row("orszag-tang", "closest pair / h", f"{closest_pair(final, c):.3f}")
    row("orszag-tang", "mean h |div B| / |B| at t = 0.5", f"{diag['divB_mean'][-1]:.4f}")
    row("orszag-tang", "steps / wall time", f"{len(diag['time']) - 1} / {wall:.0f} s",
        "ndspmhd 480 / 26 s")


def cleaning_section(quick):
    n = 64 if quick else 128
    figs = {}
    for cleaning in ("none", "hyperbolic"):
        start = time.perf_counter()
        p, c = orszag_tang(n, **{**SCHEME, "cleaning": cleaning})
        final, diag = _run(p, c, 0.5)
        figs[cleaning] = f = _orszag_tang_figures(final, diag, c)
        wall = time.perf_counter() - start
        label = f"({n}^2, cleaning {cleaning})"
        row("cleaning", f"OT total-energy error {label}", f"{f['dE']:.2e}", "<= 1e-3",
            f["dE"] <= 1e-3)
        row("cleaning", "OT rho min / max", f"{f['rho_min']:.4f} / {f['rho_max']:.4f}",
            "grid 0.0845 / 0.4956")
        row("cleaning", "OT closest pair / h", f"{f['pair']:.3f}")
        row("cleaning", "OT steps / wall time", f"{len(diag['time']) - 1} / {wall:.0f} s")
    ratio = figs["none"]["divB"] / figs["hyperbolic"]["divB"]
    row("cleaning", "OT mean h|div B|/|B|, none / clean",
        f"{figs['none']['divB']:.4f} / {figs['hyperbolic']['divB']:.4f}", ">= 5x lower",
        ratio >= 5)
    n_loop = 32 if quick else 64
    for cleaning in ("none", "hyperbolic"):
        p, c = field_loop(n_loop, **{**SCHEME, "cleaning": cleaning})
        final, diag = _run(p, c, 2.0)
        emag = np.asarray(diag["magnetic_energy"])
        row("cleaning", f"field loop E_mag(t=2)/E_mag(0) ({2 * n_loop}x{n_loop}, {cleaning})",
            f"{emag[-1] / emag[0]:.4f}")


SECTIONS = ("brio-wu", "linear-waves", "cp-alfven", "blast-wave", "orszag-tang",
            "cleaning")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced sizes")
    ap.add_argument("--only", default=",".join(SECTIONS),
                    help=f"comma-separated sections ({', '.join(SECTIONS)})")
    ap.add_argument("--ot-tensile-energy", default=None, choices=("paper", "conservative"),
                    help="tensile_energy of the Orszag-Tang run (default: the config default)")
    ap.add_argument("--paper-scheme", action="store_true",
                    help="2D problems with the paper's R (eps 0.8, n 5) and no Borve term")
    ap.add_argument("--set", action="append", default=[], metavar="key=value",
                    help="a Config change for the 2D problems (repeatable), e.g. "
                         "--set cleaning=hyperbolic --set cleaning_sigma=0.5")
    args = ap.parse_args(argv)
    if args.paper_scheme:
        SCHEME.update(PAPER_SCHEME)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"--set: expected key=value, got {item!r}")
        SCHEME[key] = _parse_value(value)  # as the CLI's --set: numbers, true/false, text
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = set(only) - set(SECTIONS)
    if unknown:
        ap.error(f"unknown sections {sorted(unknown)}; allowed: {', '.join(SECTIONS)}")
    print(f"  {'test':<14} {'quantity':<34} {'value':>14} {'target':>18} {'ok':>4}")
    if "brio-wu" in only:
        brio_wu_section(args.quick)
    if "linear-waves" in only:
        linear_wave_section(args.quick)
    if "cp-alfven" in only:
        cp_alfven_section(args.quick)
    if "blast-wave" in only:
        blast_wave_section(args.quick)
    if "orszag-tang" in only:
        orszag_tang_section(args.quick, args.ot_tensile_energy)
    if "cleaning" in only:
        cleaning_section(args.quick)
    failed = [r for r in ROWS if r[4] == "NO"]
    print(f"\n{len(ROWS)} rows, {len(failed)} below target")
    return 0


if __name__ == "__main__":
    sys.exit(main())
