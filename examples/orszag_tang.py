"""Orszag-Tang vortex (paper Fig. 3): run, write orszag_tang.h5 and orszag_tang.png (density
at t = 0.5), print the energy error and the density extrema.

    python examples/orszag_tang.py [--resolution 128] [--out-dir DIR]
"""

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from _common import parser, paths  # noqa: E402

from jspmhd.plotting import plot_map  # noqa: E402
from jspmhd.problems import orszag_tang  # noqa: E402
from jspmhd.simulation import run  # noqa: E402
from jspmhd.validation import energy_error  # noqa: E402


def main():
    args = parser(__doc__.splitlines()[0], 128, 0.5).parse_args()
    h5, png = paths(args, "orszag_tang")
    particles, config = orszag_tang(int(args.resolution))
    final, diag = run(particles, config, args.t_end, out=h5, output_every=0.1,
                      problem="orszag-tang", progress=not args.no_progress)
    rho = np.asarray(final.rho)
    print(f"relative total-energy error {energy_error(diag):.2e} (target <= 1e-3)")
    print(f"rho in [{rho.min():.4f}, {rho.max():.4f}] (grid solution [0.0845, 0.4956])")
    plot_map(final, field="rho", box=config.box, nx=256,
             title=f"Orszag-Tang density, t = {args.t_end}, {final.n} particles", out=png)
    print(f"wrote {h5} and {png}")


if __name__ == "__main__":
    main()
