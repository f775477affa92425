"""Field-loop advection (Gardiner & Stone 2005): run, write field_loop.h5 and field_loop.png
(|B| at t = 0 and t_end), print the decay of the magnetic energy.

    python examples/field_loop.py [--resolution 64] [--t-end 2] [--out-dir DIR]
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import parser, paths  # noqa: E402

from jspmhd.problems import field_loop  # noqa: E402
from jspmhd.render import render_grid  # noqa: E402
from jspmhd.simulation import run  # noqa: E402


def main():
    args = parser(__doc__.splitlines()[0], 64, 2.0).parse_args()
    h5, png = paths(args, "field_loop")
    particles, config = field_loop(int(args.resolution))
    final, diag = run(particles, config, args.t_end, out=h5, output_every=0.5,
                      problem="field-loop", progress=not args.no_progress)
    emag = np.asarray(diag["magnetic_energy"])
    print(f"magnetic energy E(t_end)/E(0) = {emag[-1] / emag[0]:.4f}")
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.2))
    for ax, state, label in ((axes[0], particles, "t = 0"), (axes[1], final, f"t = {args.t_end}")):
        image, extent = render_grid(state, field="B", box=config.box, nx=256)
        im = ax.imshow(np.asarray(image), origin="lower", extent=extent, vmin=0, vmax=1.2e-3)
        ax.set_title(f"|B|, {label}")
    fig.colorbar(im, ax=axes)
    fig.savefig(png, dpi=120, bbox_inches="tight")
    print(f"wrote {h5} and {png}")


if __name__ == "__main__":
    main()
