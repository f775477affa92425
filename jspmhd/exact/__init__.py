"""Exact reference solutions: ideal-MHD Riemann problems (coplanar with compound waves, and
non-coplanar in the regular seven-wave case) and linear MHD waves.

Units mu0 = 1 (magnetic pressure B^2/2). Pure numpy (float64).
"""

from ._linear_wave import linear_wave, linear_wave_eigenvector
from ._riemann import mhd_riemann, mhd_riemann_structure

__all__ = ["linear_wave", "linear_wave_eigenvector", "mhd_riemann", "mhd_riemann_structure"]
