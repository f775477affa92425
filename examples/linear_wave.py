"""Linear MHD waves (Stone et al. 2008): convergence of the L1 error after one period with the
dissipation off, written to linear_wave.png (and linear_wave.h5 for the finest fast wave).

    python examples/linear_wave.py [--resolution 64] [--out-dir DIR]

(--resolution is the finest of 16, 32, ... particles per wavelength. With the current engine the
ideal equations are unstable for beta < 1 beyond about N T ~ 35, N particles per wavelength and T
the period: see jspmhd/problems/linear_wave.py.)
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _common import parser, paths  # noqa: E402

import jspmhd  # noqa: E402
from jspmhd.problems import linear_wave, linear_wave_period  # noqa: E402
from jspmhd.simulation import run  # noqa: E402
from jspmhd.validation import linear_wave_error  # noqa: E402


def main():
    args = parser(__doc__.splitlines()[0], 64, 0.0).parse_args()
    h5, png = paths(args, "linear_wave")
    resolutions = [n for n in (16, 32, 64, 128, 256, 512) if n <= args.resolution]
    base = jspmhd.Config(box=jspmhd.Box([0.0], [1.0])).ideal()
    fig, ax = plt.subplots(figsize=(5, 4))
    for kind in ("fast", "alfven", "slow"):
        errors = []
        for n in resolutions:
            p, c = linear_wave(kind, resolution=n, config=base)
            out = h5 if (kind == "fast" and n == resolutions[-1]) else None
            final, _ = run(p, c, linear_wave_period(kind), out=out, progress=False, log=None)
            errors.append(linear_wave_error(final, p, 5.0 / 3.0))
        print(kind, " ".join(f"{n}:{e:.3e}" for n, e in zip(resolutions, errors)),
              "ratios", " ".join(f"{a / b:.2f}" for a, b in zip(errors, errors[1:])))
        ax.loglog(resolutions, errors, "o-", label=kind)
    ref = np.asarray(resolutions, float)
    ax.loglog(ref, errors[0] * (ref / ref[0]) ** -2.0, "k--", lw=0.8, label="N^-2")
    ax.set_xlabel("particles per wavelength")
    ax.set_ylabel("L1 error after one period")
    ax.legend()
    fig.savefig(png, dpi=120, bbox_inches="tight")
    print(f"wrote {png}")


if __name__ == "__main__":
    main()
