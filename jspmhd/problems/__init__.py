"""Initial-value problems: each ``setup(resolution, ...) -> (particles, config)``."""

from ._registry import (
    MHD_DEFAULTS,
    PROBLEMS,
    ProblemSpec,
    default_config,
    get_problem,
    register_problem,
)
from .blast_wave import blast_wave, blast_wave_3d
from .brio_wu import brio_wu
from .cp_alfven import (
    cp_alfven,
    cp_alfven_error,
    cp_alfven_exact,
    cp_alfven_geometry,
    cp_alfven_period,
)
from .field_loop import field_loop
from .linear_wave import linear_wave, linear_wave_period
from .orszag_tang import orszag_tang
from .rotor import rotor
from .ryu_jones import ryu_jones_2a
from .shock_tube import shock_tube

__all__ = [
    "MHD_DEFAULTS",
    "PROBLEMS",
    "default_config",
    "ProblemSpec",
    "get_problem",
    "register_problem",
    "blast_wave",
    "blast_wave_3d",
    "brio_wu",
    "cp_alfven",
    "cp_alfven_error",
    "cp_alfven_exact",
    "cp_alfven_geometry",
    "cp_alfven_period",
    "field_loop",
    "linear_wave",
    "linear_wave_period",
    "orszag_tang",
    "rotor",
    "ryu_jones_2a",
    "shock_tube",
]
