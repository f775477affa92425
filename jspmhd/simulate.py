"""Deprecated alias of `jspmhd.simulation`, the module behind `jspmhd.simulate`.

``from jspmhd.simulation import run`` keeps working for a deprecation period, with a
DeprecationWarning; import from `jspmhd.simulation` instead. Importing this module makes the
attribute ``jspmhd.simulate`` this module (Python's import system does that), so the module
is callable: ``jspmhd.simulate(particles, config, t_end)`` still runs `simulate`.
"""

import sys
import types
import warnings

from .simulation import *  # noqa: F403
from .simulation import __all__, simulate  # noqa: F401

warnings.warn("the module jspmhd.simulate is deprecated: import from jspmhd.simulation "
              "(jspmhd.simulate stays the function)", DeprecationWarning, stacklevel=2)


class _CallableModule(types.ModuleType):
    def __call__(self, *args, **kwargs):
        return simulate(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
