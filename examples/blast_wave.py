"""2D MHD blast wave (paper Fig. 2): run, write blast_wave.h5 and blast_wave.png (log rho,
log P, log magnetic pressure, specific kinetic energy), print the closest pair and the shock
radii along and across the field.

    python examples/blast_wave.py [--resolution 100] [--out-dir DIR]
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import parser, paths  # noqa: E402

from jspmhd.problems import blast_wave  # noqa: E402
from jspmhd.render import render_grid  # noqa: E402
from jspmhd.simulation import run  # noqa: E402
from jspmhd.validation import closest_pair, energy_error, shock_radius  # noqa: E402


def main():
    args = parser(__doc__.splitlines()[0], 100, 0.02).parse_args()
    h5, png = paths(args, "blast_wave")
    particles, config = blast_wave(int(args.resolution))
    final, diag = run(particles, config, args.t_end, out=h5, output_every=args.t_end / 4,
                      problem="blast-wave", progress=not args.no_progress)
    radii = shock_radius(final, config)
    print(f"closest pair / h = {closest_pair(final, config):.3f} (target > 0.2)")
    print(f"density-peak radius along the field {radii['along']:.4f} (grid 0.299), "
          f"across {radii['across']:.4f} (grid 0.314)")
    print(f"relative total-energy error {energy_error(diag):.2e}")

    B = np.asarray(final.B)
    v = np.asarray(final.v)
    maps = {
        "log10 rho": np.log10(np.asarray(final.rho)),
        "log10 P": np.log10(np.asarray(final.pressure)),
        "log10 B^2/2": np.log10(0.5 * np.sum(B**2, -1)),
        "v^2/2": 0.5 * np.sum(v**2, -1),
    }
    fig, axes = plt.subplots(2, 2, figsize=(9, 8))
    for ax, (name, q) in zip(axes.flat, maps.items()):
        image, extent = render_grid(final, field=q, box=config.box, nx=200)
        image = np.asarray(image)
        ax.contour(image, levels=30, extent=extent, linewidths=0.6)
        ax.set_title(name)
        ax.set_aspect("equal")
    fig.suptitle(f"MHD blast wave, t = {args.t_end}, {final.n} particles")
    fig.savefig(png, dpi=120, bbox_inches="tight")
    print(f"wrote {h5} and {png}")


if __name__ == "__main__":
    main()
