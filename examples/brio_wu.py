"""Brio & Wu (1988) shock tube (paper Fig. 1): run, write brio_wu.h5 and brio_wu.png, and
print the L1 errors against the exact solution.

    python examples/brio_wu.py [--resolution 1428.57] [--out-dir DIR]
"""

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from _common import parser, paths  # noqa: E402

import jspmhd  # noqa: E402
from jspmhd.exact import mhd_riemann  # noqa: E402
from jspmhd.plotting import plot_profiles  # noqa: E402
from jspmhd.problems.brio_wu import (  # noqa: E402
    BRIO_WU_GAMMA,
    BRIO_WU_LEFT,
    BRIO_WU_RESOLUTION,
    BRIO_WU_RIGHT,
    brio_wu,
)
from jspmhd.simulation import run  # noqa: E402
from jspmhd.validation import l1_error_1d  # noqa: E402


def main():
    args = parser(__doc__.splitlines()[0], BRIO_WU_RESOLUTION, 0.1).parse_args()
    h5, png = paths(args, "brio_wu")
    particles, config = brio_wu(args.resolution)
    final, _ = run(particles, config, args.t_end, out=h5, output_every=args.t_end / 4,
                   problem="brio-wu", progress=not args.no_progress)

    exact = lambda x: mhd_riemann(BRIO_WU_LEFT, BRIO_WU_RIGHT, BRIO_WU_GAMMA, x,  # noqa: E731
                                  args.t_end)
    errors = l1_error_1d(final, exact)
    print("L1 errors (|x| < 0.45):", {k: round(v, 5) for k, v in errors.items()})

    xs = np.linspace(-0.5, 0.5, 4001)
    ex = exact(xs)
    names = ("rho", "P", "vx", "vy", "By", "u")
    fields = {n: jspmhd.validation.field(final, n) for n in names}
    ex_u = ex["P"] / ((BRIO_WU_GAMMA - 1) * ex["rho"])
    curves = {n: (xs, ex_u if n == "u" else ex[n]) for n in names}
    plot_profiles(np.asarray(final.x[:, 0]), fields, exact=curves, fixed=final.fixed,
                  title=f"Brio-Wu, t = {args.t_end}, {final.n} particles", out=png)
    print(f"wrote {h5} and {png}")


if __name__ == "__main__":
    main()
