"""Runtime checks shared by the entry points: no call returns a wrong state silently.

`checked(value, config, flags)`: for each (flag, message), outside a trace a True flag raises
RuntimeError(message) at once; inside a trace ``config.checks == "raise"`` attaches an
``eqx.error_if`` (the compiled program raises the same message when it runs) and
``"off"`` leaves the flags to the caller (tuning loops, vmapped scans).
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np

OVERFLOW = ("the neighbour list overflowed (a buffer of config.neighbours is too small for "
            "this state); size it with jspmhd.ensure_neighbours(particles, "
            "config.replace(neighbours=None)), or use jspmhd.run, which re-allocates; if "
            "the positions moved since h was solved (h may then need to grow past the "
            "list's skin), solve h again with jspmhd.make_particles")


def is_concrete(tree) -> bool:
    """True if no leaf of ``tree`` is a tracer (an eager call)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(tree))


def checked(value, config, flags, *, where: str):
    """``value`` with the checks of ``flags`` (a sequence of (bool scalar, message)).

    Args:
        value: any pytree with at least one array leaf (returned unchanged, or wrapped by
            ``eqx.error_if`` under a trace).
        config: the `Config` (its static ``checks``).
        flags: (flag, message) pairs; a True flag is an error.
        where: the entry point's name, put in front of the messages.

    Raises: RuntimeError outside a trace (the first flag that is True).
    """
    if config.checks == "off":
        return value
    flags = list(flags)
    if is_concrete(tuple(f for f, _ in flags)):
        for flag, message in flags:
            if bool(np.asarray(flag)):
                raise RuntimeError(f"{where}: {message}")
        return value
    for flag, message in flags:
        value = eqx.error_if(value, flag, f"{where}: {message}")
    return value
