"""Dense tangents for the initial carry of a differentiated loop: `tie_tangents`.

Why: JAX linearizes a ``lax.scan`` by a fixed point over which carry leaves have non-zero
tangents. It starts from the leaves of the initial carry that have one and linearizes the
whole body again each time a carry output gains a tangent that its input lacked. A run
differentiated with respect to a config parameter (``tensile_eps``) starts from a state
without tangents; after one step every evolved field has one, and after one more pass the
fixed point is confirmed. So the step was linearized three times per scan, and again for
each level of the scan of scans and for each pass of the enclosing fixed point. Where the
initial carry already has a tangent on every leaf that a step changes, the first pass is the
fixed point. That is where the time of tracing a gradient through a run went: tracing
``jax.grad`` of the tuning objective took 11.5 s, ten times the forward pass.

The tangents added are structural zeros: ``t + 0 * s`` with ``s`` a sum of the anchor's
tangents, so that JAX sees them depend on the differentiated inputs. The gradients are those
of the loop without them: the transposed ``0 * s`` adds exact zeros.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._state import Particles

__all__ = ["tie_tangents", "tie_evolved"]


@jax.custom_jvp
def _tied(tree, anchor):
    return tree


@_tied.defjvp
def _tied_jvp(primals, tangents):
    tree, _ = primals
    t_tree, t_anchor = tangents
    # (custom_jvp hands the rule dense zeros for the inputs without a tangent; a zero that
    # does not depend on a tangent input would still be a symbolic zero to the loop)
    parts = [jnp.sum(t) for t in jax.tree.leaves((t_tree, t_anchor))]
    tie = sum(parts[1:], parts[0]) * 0
    return tree, jax.tree.map(lambda t: t + tie.astype(t.dtype), t_tree)


def tie_tangents(tree, anchor, where=None):
    """``tree`` unchanged, with a (zero) tangent on every inexact array leaf whenever
    anything in ``tree`` or ``anchor`` is differentiated (forward or reverse mode); no effect
    otherwise.

    Call it on a loop's initial carry, with the loop's differentiable constants as
    ``anchor`` (the config, the output times), so that JAX's linearization of the loop
    reaches its fixed point in one pass (see the module docstring).

    Args:
        tree: the initial carry (a pytree).
        anchor: a pytree the loop's body closes over or scans over (its inexact arrays
            count; other leaves are ignored).
        where: a boolean pytree prefix of ``tree`` (an `equinox.partition` filter): the
            leaves to tie (default: all). Leave out the constants of the loop (the particle
            masses): a tangent on them would only add work to the backward pass (the
            transposed gathers of m_b).

    Returns: ``tree``.
    """
    chosen, rest = eqx.partition(tree, True if where is None else where)
    tied, untied = eqx.partition(chosen, eqx.is_inexact_array)
    anchor = eqx.filter(anchor, eqx.is_inexact_array)
    if not jax.tree.leaves((tied, anchor)):
        return tree
    return eqx.combine(_tied(tied, anchor), untied, rest)


def tie_evolved(tree, anchor):
    """`tie_tangents` on every leaf of a loop state ``tree`` that a step evolves: all but the
    masses ``m`` of each `Particles` in it (the constants of a run).

    Args: tree (a loop's initial carry), anchor: as for `tie_tangents`.

    Returns: ``tree``.
    """
    def spec(node):
        if isinstance(node, Particles):
            return eqx.tree_at(lambda p: p.m, jax.tree.map(lambda _: True, node), False)
        return True

    return tie_tangents(tree, anchor,
                        jax.tree.map(spec, tree, is_leaf=lambda x: isinstance(x, Particles)))
