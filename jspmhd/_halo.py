"""The rows one device owns, its halo, and how its reductions combine.

An evaluation (`jspmhd.equations`) works on per-particle arrays with one row per particle.
On one device (`LOCAL`) these are all the particles and every method below is the identity
or a plain reduction. In a slab decomposition (`SlabRows`, inside ``jax.shard_map`` over a
one-axis mesh) a device's arrays are its own block of ``n_own`` particles (sorted along
axis 0 of the positions, `jspmhd.sharding.spatial_order`) with halos of ``halo`` rows on
either side: the last ``halo`` particles of the device before it and the first ``halo`` of
the one after it (periodically), received by ``ppermute``. The local rows are kept in
increasing global order (the wrapped halo goes after the own rows on the first device and
before them on the last), so that a cell list built on them orders every particle's
neighbours as on one device, and the pair sums add in the same order: on the box's cell grid
the sharded evaluation equals the single-device one bit for bit up to the cross-device
reductions. Each device searches on a grid over its own stretch of axis 0
(`SlabRows.local_grid`), whose cells can bin a particle on a cell edge differently by a
rounding: the neighbours of a row may then come in another order (round-off, 1e-14 relative
in the right-hand side of Orszag-Tang 128^2 on 4 devices).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array


@dataclasses.dataclass(frozen=True)
class LocalRows:
    """All rows are the device's own (one device). Hashable: a static argument."""

    sharded = False

    def extend(self, a: Array) -> Array:
        """(n_own, ...) -> the local rows (here the same)."""
        return a

    def own(self, a: Array) -> Array:
        """local rows -> (n_own, ...) (here the same)."""
        return a

    def refresh(self, a: Array) -> Array:
        """The halo rows of ``a`` replaced by their owners' values (here the same)."""
        return a

    def active(self, n: int) -> Array | None:
        """(n,) bool, True on the own rows; None where all are."""
        return None

    def max(self, a: Array) -> Array:
        """Largest value over the own rows (every device's), a scalar."""
        return jnp.max(a)

    def min(self, a: Array) -> Array:
        """Smallest value over the own rows (every device's), a scalar."""
        return jnp.min(a)

    def all_max(self, a: Array) -> Array:
        """Elementwise largest value of a device-local array over the devices."""
        return a

    def shortfall(self, x_own: Array, radius: Array, box) -> Array:
        """How far the halo falls short of the search radius (`SlabRows.shortfall`): 0 here,
        every particle is seen."""
        return jnp.zeros((), x_own.dtype)

    def local_grid(self, capacity, positions: Array, box):
        """The cell grid this device's neighbour search runs on (`SlabRows.local_grid`):
        here the whole box's. Returns (capacity, positions, box, excess): excess, a scalar
        length, > 0 where rows lie outside that grid (-inf here: the grid is the box's)."""
        return capacity, positions, box, jnp.full((), -jnp.inf, positions.dtype)


LOCAL = LocalRows()


@dataclasses.dataclass(frozen=True)
class SlabRows(LocalRows):
    """The rows of one device of a slab decomposition (see the module doc).

    Attributes: axis_name: the mesh axis; devices: its size D (>= 2); n_own: the particles
    per device; halo: the halo rows on each side (1 <= halo <= n_own / 2); window: the
    fraction of axis 0 that each device's cell grid spans (`local_grid`; >= 1: the box).
    """

    axis_name: str = "particles"
    devices: int = 2
    n_own: int = 1
    halo: int = 1
    window: float = 1.0

    sharded = True

    def _shift(self) -> Array:
        # [left, own, right] rolled so that the rows are in global order: the first device's
        # left halo (the last device's particles) goes last, the last device's right halo
        # (the first device's particles) first
        i = jax.lax.axis_index(self.axis_name)
        return jnp.where(i == 0, -self.halo, jnp.where(i == self.devices - 1, self.halo, 0))

    def own_start(self) -> Array:
        """The index of the first own row among the local rows (0, halo or 2 halo)."""
        return self.halo + self._shift()

    def extend(self, a: Array) -> Array:
        d, k = self.devices, self.halo
        left = jax.lax.ppermute(a[-k:], self.axis_name, [(j, (j + 1) % d) for j in range(d)])
        right = jax.lax.ppermute(a[:k], self.axis_name, [(j, (j - 1) % d) for j in range(d)])
        return jnp.roll(jnp.concatenate([left, a, right]), self._shift(), axis=0)

    def own(self, a: Array) -> Array:
        return jax.lax.dynamic_slice_in_dim(a, self.own_start(), self.n_own, axis=0)

    def refresh(self, a: Array) -> Array:
        return self.extend(self.own(a))

    def active(self, n: int) -> Array:
        iota = jnp.arange(n)
        start = self.own_start()
        return (iota >= start) & (iota < start + self.n_own)

    # (all_gather, not pmax / pmin: it is differentiable, and the time step and a global
    # cleaning speed are differentiated through)
    def max(self, a: Array) -> Array:
        return jnp.max(jax.lax.all_gather(jnp.max(self.own(a)), self.axis_name))

    def min(self, a: Array) -> Array:
        return jnp.min(jax.lax.all_gather(jnp.min(self.own(a)), self.axis_name))

    def all_max(self, a: Array) -> Array:
        return jax.lax.pmax(jax.lax.stop_gradient(a), self.axis_name)

    def shortfall(self, x_own: Array, radius: Array, box) -> Array:
        """How far the halo falls short: the largest search radius ``radius`` (scalar) minus
        the smallest distance along axis 0 between this device's particles and a particle
        it does not see (the other devices' rows that are not in its halo), the largest
        over the devices (a scalar; > 0: a neighbour may be missing, the list is not to be
        trusted). ``x_own`` (n_own, ndim): the own positions (see `spans`, `unseen_gap`)."""
        x_own, radius = jax.lax.stop_gradient((x_own, radius))
        length, periodic = box.size[0], box.periodic[0]
        bounds = spans(x_own[:, 0], self.halo, length, periodic, jnp)
        every = jax.lax.all_gather(bounds, self.axis_name)  # (D, 8)
        i = jax.lax.axis_index(self.axis_name)
        gap = unseen_gap(every, i, self.devices, length, periodic, jnp)
        return jax.lax.pmax(radius - gap, self.axis_name)

    def local_grid(self, capacity, positions: Array, box):
        """The neighbour search of this device's rows on a grid over its stretch of axis 0
        only, so that the per-cell tables of the search (cells x candidate slots) scale
        with the rows a device holds, not with the box.

        On axis 0 the grid has ``ceil(window n0) + 1`` of the box's n0 cells, each as wide
        as the box's, from the lowest of the rows; the axis is open there. On a periodic
        axis 0 the coordinates are first taken within half a box of the device's middle
        own particle, as ``x + k L`` (k in {-1, 0, 1}), the arithmetic of the whole box's
        periodic images, so that every pair is tested on the same separation. Rows beyond
        the grid's end are binned into its last cells (the list stays exact; those cells
        only grow): ``excess`` > 0 says so, and the caller reports it as a halo shortfall
        (the particles are to be re-sorted). Where the window would not save a cell, the
        box has fewer than 3 cells along axis 0 or the capacity has two grids, the box's
        grid is kept.

        Args: capacity (`jspmhd.neighbours.NeighbourCapacity`); positions (R, ndim) the
            local rows; box (`jspmhd.Box`).

        Returns: (capacity, positions, box, excess) for `jspmhd.neighbours.build`.
        """
        from .neighbours import _image_count, _wrap

        nc = tuple(capacity.cells_per_axis)
        cells = min(nc[0], math.ceil(self.window * nc[0]) + 1)
        if capacity.two_grids or nc[0] < 3 or cells >= nc[0]:
            return LocalRows.local_grid(self, capacity, positions, box)
        x = jax.lax.stop_gradient(positions)
        length = box.size[0]
        u = x[:, 0]
        if box.periodic[0]:
            u = _wrap(x, box)[:, 0]
            ref = u[self.own_start() + self.n_own // 2]
            u = u + _image_count(ref - u, length) * length
        width = length / nc[0]
        lower = jnp.min(u)
        upper = lower + cells * width
        grid_box = type(box)(box.lower, box.upper, (False,) + tuple(box.periodic[1:]))
        grid_box = eqx.tree_at(lambda b: (b.lower, b.upper), grid_box,
                               (box.lower.at[0].set(lower), box.upper.at[0].set(upper)))
        return (capacity.replace(cells_per_axis=(cells,) + nc[1:]), x.at[:, 0].set(u),
                grid_box, jnp.max(u) - upper)


def spans(u, halo: int, length, periodic: bool, xp=np):
    """The intervals of axis 0 that one device's rows cover: all of them, those it does not
    send to the device before it (rows ``halo:``), to the one after it (``:-halo``), to
    either (``halo:-halo``). On a periodic axis the coordinates are taken within half a box
    of the device's middle particle (any choice of images is safe: an interval holds its
    particles, so the distance between two intervals, over the images, is at most that
    between their particles; it is exact for compact slabs, whose intervals are disjoint).

    Args: u (n_own,) the coordinates along axis 0; halo; length: the box along axis 0;
        periodic: whether that axis is; xp: numpy or jax.numpy.

    Returns: bounds (8,): (lo, hi) of the four parts, (inf, -inf) where a part is empty.
    """
    ref = u[u.shape[0] // 2]
    off = u - ref
    if periodic:
        off = off - length * xp.round(off / length)
    u = ref + off
    n = u.shape[0]
    bounds = []
    for part in (u, u[halo:], u[:n - halo], u[halo:n - halo]):
        if part.shape[0] == 0:
            bounds += [xp.inf, -xp.inf]
        else:
            bounds += [xp.min(part), xp.max(part)]
    return xp.stack([xp.asarray(b, dtype=u.dtype) for b in bounds])


def unseen_gap(every, i, devices: int, length, periodic: bool, xp=np):
    """The smallest distance along axis 0 from device ``i``'s rows to the rows it does not
    see: of the device after it, those it does not send back (``halo:``); of the one before
    it, ``:-halo``; of a device that is both (two devices), ``halo:-halo``; of every other
    device, all. ``every`` (D, 8): `spans` of every device. Returns a scalar (inf: all
    seen)."""
    e = xp.arange(devices)
    after, before = e == (i + 1) % devices, e == (i - 1) % devices
    part = xp.where(after & before, 3, xp.where(after, 1, xp.where(before, 2, 0)))
    lo = xp.take_along_axis(every, (2 * part)[:, None], axis=1)[:, 0]
    hi = xp.take_along_axis(every, (2 * part + 1)[:, None], axis=1)[:, 0]
    a0, a1 = every[i, 0], every[i, 1]
    # (the coordinates of two devices lie within half a box of their references, which are
    # inside the box: images up to two boxes away)
    shifts = tuple(k * length for k in (-2, -1, 0, 1, 2)) if periodic else (0.0,)
    gap = xp.min(xp.stack([xp.maximum(lo + s - a1, a0 - (hi + s)) for s in shifts]), axis=0)
    return xp.min(xp.where(e == i, xp.inf, gap))
