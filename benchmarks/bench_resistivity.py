"""The artificial-resistivity choice on 1D shock tubes: L1 error of every component.

    python benchmarks/bench_resistivity.py                       # both problems, all choices
    python benchmarks/bench_resistivity.py --problems ryu-jones-2a --choices switch-shear
    python benchmarks/bench_resistivity.py --factor 0.25         # 4x coarser (a quick look)

For each problem (``ryu-jones-2a``: the non-coplanar Ryu & Jones 2a tube, all seven waves;
``brio-wu``) at the Brio-Wu spacing (0.0007 in the denser state; ``--factor`` scales the
resolution) and each resistivity choice

    alpha_B: ``switch`` (Tricco & Price 2013, alpha_B = min(h |grad B|/|B|, 1), the Config
             default) or ``fixed`` (alpha_B = 1, ndspmhd's shock-tube setting)
    v_sig,B: ``shear`` |v_ab x r_hat| (Phantom; the problems' default), ``velocity``
             |v_a - v_b| (ndspmhd's) or ``fast`` (the viscosity's signal speed, the paper's)

everything else as the problem sets it up (Ryu & Jones in ndspmhd's domain [-1.5, 1.5]
unless ``--default-domain``), it prints the volume-weighted L1 errors over
|x| < 0.45 (`jspmhd.validation.l1_error_1d`) of rho, P, vx, vy, vz, By, Bz against the exact
solution (`jspmhd.exact.mhd_riemann`), and ndspmhd's figures next to them (Brio-Wu: the
reference README's; Ryu & Jones 2a: ``NDSPMHD_RYU_JONES_2A``). One run at the Brio-Wu spacing
takes ~30 s on one core.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jspmhd.exact import mhd_riemann
from jspmhd.problems import get_problem
from jspmhd.simulation import run
from jspmhd.switches import Constant, TriccoPrice2013
from jspmhd.validation import l1_error_1d

FIELDS = ("rho", "P", "vx", "vy", "vz", "By", "Bz")
#: ndspmhd on Brio-Wu, 720 + 90 particles, alpha_B = 1 (the reference README)
NDSPMHD_BRIO_WU = {"rho": 0.0075, "P": 0.0116, "vx": 0.0266, "vy": 0.0383, "By": 0.0193}
#: ndspmhd (rev 524db2d1, 1D, its default input: thermal energy, viscosity switch alpha >= 0.1,
#: fixed alpha_B = 1 with v_sig,B = |v_a - v_b|, conductivity switch) on Ryu & Jones 2a with
#: its shock setup (setup_shock1DND_mhd2.f90, states from a .shk file, 6 fixed particles per
#: end) widened to [-1.5, 1.5] so that its drifting inflow boundary stays far away; psep
#: 0.000756 (left spacing 0.0007); same L1 measure, |x| < 0.45, t = 0.2.
NDSPMHD_RYU_JONES_2A = {"rho": 0.0039, "P": 0.0059, "vx": 0.00095, "vy": 0.0029, "vz": 0.0026,
                        "By": 0.0037, "Bz": 0.0032}
NDSPMHD = {"brio-wu": NDSPMHD_BRIO_WU, "ryu-jones-2a": NDSPMHD_RYU_JONES_2A}
SWITCHES = {"switch": lambda: TriccoPrice2013(alpha_max=1.0), "fixed": lambda: Constant(1.0)}
SIGNALS = ("shear", "velocity", "fast")
CHOICES = tuple(f"{a}-{s}" for a in SWITCHES for s in SIGNALS)
PROBLEMS = ("ryu-jones-2a", "brio-wu")
#: the domain of ndspmhd's Ryu & Jones run (the problem's default is (-0.5, 0.5), where the
#: boundary layers come within 0.05 of the measured |x| < 0.45 and raise every error ~25%)
DOMAINS = {"ryu-jones-2a": (-1.5, 1.5)}


def measure(problem: str, choice: str, factor: float = 1.0,
            t_end: float | None = None, domain: bool = True) -> dict[str, float]:
    """L1 errors of FIELDS for one problem and resistivity choice ("fixed-velocity", ...) at
    t_end (default: the problem's), in ndspmhd's domain (`DOMAINS`), or with ``domain=False``
    in the problem's default one."""
    if choice not in CHOICES:
        raise ValueError(f"choice: got {choice!r}; allowed: {', '.join(CHOICES)}")
    switch, signal = choice.split("-")
    spec = get_problem(problem)
    resolution = spec.parameters["resolution"] * factor
    extent = {"x_range": DOMAINS[problem]} if domain and problem in DOMAINS else {}
    particles, config = spec.setup(resolution, resistivity=SWITCHES[switch](),
                                   resistivity_signal=signal, **extent)
    rp = spec.riemann_problem(config)
    t_end = spec.t_end if t_end is None else t_end
    final, _ = run(particles, config, t_end, progress=False, log=None)

    def exact(x):
        return mhd_riemann(rp["left"], rp["right"], rp["gamma"], x, t_end, x0=rp["x0"])

    return l1_error_1d(final, exact, FIELDS)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", default=",".join(PROBLEMS))
    ap.add_argument("--choices", default=",".join(CHOICES))
    ap.add_argument("--factor", type=float, default=1.0,
                    help="resolution relative to the Brio-Wu spacing (default 1)")
    ap.add_argument("--t-end", type=float, default=None,
                    help="end time (default: the problem's, 0.2 and 0.1)")
    ap.add_argument("--default-domain", action="store_true",
                    help="the problems' default x_range instead of ndspmhd's (Ryu & Jones: "
                         "(-0.5, 0.5) instead of (-1.5, 1.5))")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'problem':<14} {'alpha_B-v_sig,B':<16}" + "".join(f"{f:>9}" for f in FIELDS)
          + f"{'wall':>7}", flush=True)
    for problem in args.problems.split(","):
        for choice in args.choices.split(","):
            start = time.perf_counter()
            err = measure(problem, choice, args.factor, args.t_end,
                          domain=not args.default_domain)
            wall = time.perf_counter() - start
            rows.append({"problem": problem, "choice": choice, "wall": wall, **err})
            print(f"{problem:<14} {choice:<16}" + "".join(f"{err[f]:9.5f}" for f in FIELDS)
                  + f"{wall:6.0f}s", flush=True)
        if problem in NDSPMHD and args.factor == 1.0 and args.t_end is None:
            ref = NDSPMHD[problem]
            print(f"{problem:<14} {'ndspmhd':<16}" + "".join(
                f"{ref[f]:9.5f}" if f in ref else f"{'':>9}" for f in FIELDS), flush=True)
    for problem in args.problems.split(","):
        mine = [r for r in rows if r["problem"] == problem]
        moving = [f for f in FIELDS if max(r[f] for r in mine) > 1e-12]  # Brio-Wu: vz = Bz = 0
        best = {f: min(mine, key=lambda r: r[f])["choice"] for f in moving}
        print(f"best per component, {problem}: "
              + ", ".join(f"{f} {c}" for f, c in best.items()))
    return rows


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
