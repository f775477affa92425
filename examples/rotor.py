"""MHD rotor (Balsara & Spicer 1999): run, write rotor.h5 and rotor.png (density, pressure,
Mach number and magnetic pressure at t = 0.15).

    python examples/rotor.py [--resolution 316.23] [--out-dir DIR]
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import parser, paths  # noqa: E402

from jspmhd.problems import rotor  # noqa: E402
from jspmhd.render import render_grid  # noqa: E402
from jspmhd.simulation import run  # noqa: E402


def main():
    args = parser(__doc__.splitlines()[0], 100 * np.sqrt(10.0), 0.15).parse_args()
    h5, png = paths(args, "rotor")
    particles, config = rotor(args.resolution)
    final, _ = run(particles, config, args.t_end, out=h5, output_every=0.05, problem="rotor",
                   progress=not args.no_progress)
    rho, P = np.asarray(final.rho), np.asarray(final.pressure)
    v, B = np.asarray(final.v), np.asarray(final.B)
    cs = np.sqrt(float(config.gamma) * P / rho)
    maps = {"rho": rho, "P": P, "Mach": np.linalg.norm(v, axis=-1) / cs,
            "B^2/2": 0.5 * np.sum(B**2, -1)}
    fig, axes = plt.subplots(2, 2, figsize=(9, 8))
    for ax, (name, q) in zip(axes.flat, maps.items()):
        image, extent = render_grid(final, field=q, box=config.box, nx=256)
        ax.contour(np.asarray(image), levels=30, extent=extent, linewidths=0.6)
        ax.set_title(name)
        ax.set_aspect("equal")
    fig.suptitle(f"MHD rotor, t = {args.t_end}, {final.n} particles")
    fig.savefig(png, dpi=120, bbox_inches="tight")
    print(f"rho in [{rho.min():.3f}, {rho.max():.3f}], P in [{P.min():.3f}, {P.max():.3f}]")
    print(f"wrote {h5} and {png}")


if __name__ == "__main__":
    main()
