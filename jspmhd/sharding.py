"""Runs over several devices and hosts: the particle axis sharded over a 1D device mesh.

`decompose` sorts the particles into slabs along axis 0 (`spatial_order`) and splits every
per-particle array (leading axis N) into equal contiguous blocks over the devices of a
`jax.sharding.Mesh` with one axis, ``"particles"``; everything else (scalars, the config's
float leaves) is replicated. The config then carries a `SlabDecomposition`, and the
right-hand side (`jspmhd.equations`) runs in ``jax.shard_map``: each device evaluates its
own particles with halos of H rows received by ``ppermute`` from the two devices beside it
(`jspmhd._halo.SlabRows`), searching its neighbours on a cell grid over its stretch of
axis 0 only. The per-particle arithmetic is the single-device code's, so a decomposed run
equals the single-device run to round-off (the time step and the list statistics are
reduced over the devices); each evaluation reports where a particle has drifted out of the
halos' reach, and `jspmhd.run` then re-sorts. Particles sharded with `shard_particles` and
no decomposition also run: XLA's SPMD partitioner then partitions each program and
all-gathers the fields that the neighbour gathers need (the halo is the whole state).

Several hosts: call `initialize` (``jax.distributed.initialize``; the coordinator address,
process count and id come from its arguments, the ``JAX_COORDINATOR_ADDRESS`` /
``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` environment variables or a SLURM job) in every
process before anything else touches JAX; every process builds the same initial state, the
mesh spans the devices of all processes, and process 0 writes the files (`to_host` gathers
the shards).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._halo import spans, unseen_gap

__all__ = ["PARTICLE_AXIS", "SlabDecomposition", "decompose", "halo_rows_for",
           "initialize", "is_main_process", "particle_mesh", "shard_particles",
           "spatial_order", "take_rows", "to_host", "window_for"]

PARTICLE_AXIS = "particles"


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, **kwargs) -> None:
    """Join a multi-process run (``jax.distributed.initialize``), before any other JAX call.

    Arguments left None come from the environment (``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``) or from the cluster (SLURM, Open MPI), as JAX
    detects them. On CPU the collectives between processes use gloo.

    Args:
        coordinator_address: ``host:port`` of process 0.
        num_processes: the number of processes.
        process_id: this process's index (0 writes the output).
        kwargs: passed on to ``jax.distributed.initialize``.
    """
    env = os.environ
    coordinator_address = coordinator_address or env.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    if jax.config.jax_platforms in (None, "", "cpu") or "cpu" in str(jax.config.jax_platforms):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        # no persistent compilation cache here: with the steps loaded from it, the gloo
        # collectives of the 2-process CPU test hung (twice in two tries from a warm
        # cache; from a cold one it passes); each process compiles afresh
        jax.config.update("jax_enable_compilation_cache", False)
    jax.distributed.initialize(coordinator_address=coordinator_address,
                               num_processes=num_processes, process_id=process_id, **kwargs)


def is_main_process() -> bool:
    """True in process 0 (the one that writes files and prints progress)."""
    return jax.process_index() == 0


def particle_mesh(devices: int | Sequence | Mesh | None = None) -> Mesh:
    """A 1D mesh with axis ``"particles"``.

    Args:
        devices: a count (the first ``devices`` of ``jax.devices()``, over all processes), a
            sequence of devices, an existing one-axis `Mesh` (returned as is), or None (every
            device).

    Returns: the `jax.sharding.Mesh`.
    """
    if isinstance(devices, Mesh):
        if devices.axis_names != (PARTICLE_AXIS,):
            raise ValueError(f"devices: a mesh must have the one axis {PARTICLE_AXIS!r}, got "
                             f"{devices.axis_names}")
        return devices
    available = jax.devices()
    if devices is None:
        chosen = available
    elif isinstance(devices, (int, np.integer)):
        if not 1 <= int(devices) <= len(available):
            raise ValueError(f"devices: must be between 1 and the {len(available)} device(s) "
                             f"available, got {devices}")
        chosen = available[:int(devices)]
    else:
        chosen = list(devices)
        if not chosen:
            raise ValueError("devices: an empty sequence of devices")
    return Mesh(np.asarray(chosen, dtype=object), (PARTICLE_AXIS,))


def shard_particles(tree, devices: int | Sequence | Mesh | None = None, *, n: int | None = None):
    """``tree`` (e.g. `jspmhd.Particles`, or a loop state) placed on a particle mesh.

    Args:
        tree: a pytree; its arrays with leading axis ``n`` are sharded along it, the others
            replicated.
        devices: as in `particle_mesh`.
        n: the particle count (default: the leading size of ``tree.x``).

    Returns: the same pytree with every array on the mesh's devices.

    Raises: ValueError if ``n`` does not split evenly over the devices.
    """
    mesh = particle_mesh(devices)
    if n is None:
        n = int(tree.x.shape[0])
    count = mesh.devices.size
    if n % count:
        raise ValueError(f"devices: {n} particles do not split evenly over {count} devices; "
                         f"use a device count that divides {n}")
    split = NamedSharding(mesh, PartitionSpec(PARTICLE_AXIS))
    whole = NamedSharding(mesh, PartitionSpec())

    def place(a):
        if not hasattr(a, "shape") or not hasattr(a, "dtype"):
            return a
        sharding = split if (a.ndim >= 1 and a.shape[0] == n) else whole
        if jax.process_count() == 1:
            return jax.device_put(a, sharding)
        host = np.asarray(a) if _addressable(a) else to_host(a)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(place, tree)


def _addressable(a) -> bool:
    return not isinstance(a, jax.Array) or a.is_fully_addressable


def to_host(tree):
    """numpy copies of every array of ``tree``; the shards of other processes are gathered
    (a collective: every process must call it)."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    def host(a):
        if _addressable(a):
            return np.asarray(a)
        if a.is_fully_replicated:
            return np.asarray(a.addressable_data(0))
        return np.asarray(multihost_utils.process_allgather(a, tiled=True))

    return jax.tree.map(host, tree)


# the halo is sized for this factor times the search radius, so that particles may drift
# and h grow that much before the particles are re-sorted
HALO_MARGIN = 2.0
# the growth of the halos where a re-sort needs more rows than they have
_HALO_GROWTH = 1.25
# the margins tried where HALO_MARGIN does not fit in a slab
_MARGINS = (HALO_MARGIN, 1.5, 1.25, 1.1)


@dataclasses.dataclass(frozen=True)
class SlabDecomposition:
    """The particles split into slabs along axis 0 over a one-axis mesh, with halos
    (static: the `jspmhd.Config` field ``decomposition``; see `decompose`).

    Attributes:
        mesh: the one-axis `jax.sharding.Mesh` (`particle_mesh`).
        halo_rows: H, the rows each device receives from each of the two devices beside it:
            the last H particles of the one before it and the first H of the one after it
            (in the order of `spatial_order`).
        sort_cells: the cells of `spatial_key` that the particles are sorted on.
        window: the fraction of axis 0 that each device's neighbour grid spans (its own
            particles and halos, with room to drift; `window_for`); 1: the whole box.
    """

    mesh: Mesh
    halo_rows: int
    sort_cells: tuple[int, ...]
    window: float = 1.0

    @property
    def axis_name(self) -> str:
        return self.mesh.axis_names[0]

    @property
    def devices(self) -> int:
        return int(self.mesh.devices.size)


def sort_cells(box, width: float) -> tuple[int, ...]:
    """The cells of the slab order (`spatial_key`) per axis: ``width`` (the search radius)
    wide on every axis but axis 0, where they are a quarter of it (host; static)."""
    widths = np.full(len(box.periodic), float(width))
    widths[0] /= 4
    return tuple(int(c) for c in np.maximum(
        (np.asarray(box.size, np.float64) / widths).astype(np.int64), 1))


def spatial_key(positions, box, cells: tuple[int, ...], xp=np):
    """The cell of each particle in the slab order: on the grid of ``cells``
    (`sort_cells`), numbered row-major with axis 0 slowest. Args: positions (N, ndim);
    box: the `jspmhd.Box`; cells; xp: numpy or jax.numpy (the same numbers either way).
    Returns: (N,) int."""
    cells = np.asarray(cells, np.int64)
    frac = (positions - xp.asarray(box.lower)) / xp.asarray(box.size)
    frac = xp.where(xp.asarray(box.periodic), frac - xp.floor(frac), frac)
    index = xp.clip((frac * xp.asarray(cells, frac.dtype)).astype(
        np.int64 if xp is np else int), 0, cells - 1)
    strides = np.cumprod(np.concatenate([cells[1:], [1]])[::-1])[::-1]
    return xp.sum(index * xp.asarray(strides), axis=-1)


def spatial_order(positions, box, width: float, ids=None) -> np.ndarray:
    """The permutation that sorts particles into slabs along axis 0: by `spatial_key`,
    then by ``ids`` (N,) (default: the index), so that the order depends only on the
    positions and the ids, not on the order the particles come in.

    Contiguous blocks of the sorted particles are slabs of axis 0 (a device's block), the
    first and last rows of a block are its edges to within a quarter of ``width``, and
    particles of one cell are together in memory. Args: positions (N, ndim); box: the
    `jspmhd.Box`; width > 0; ids. Returns: (N,) int.
    """
    x = np.asarray(positions, dtype=np.float64)
    ids = np.arange(x.shape[0]) if ids is None else np.asarray(ids)
    return np.lexsort((ids, spatial_key(x, box, sort_cells(box, width))))


def _shortfall(x0, devices: int, halo: int, length: float, periodic: bool,
               radius: float) -> float:
    """`jspmhd._halo.SlabRows.shortfall` on the host: x0 (N,) axis-0 coordinates in device
    order."""
    blocks = np.asarray(x0, np.float64).reshape(devices, -1)
    every = np.stack([spans(b, halo, length, periodic) for b in blocks])
    return float(radius - min(unseen_gap(every, i, devices, length, periodic)
                              for i in range(devices)))


def halo_rows_for(positions, smoothing_length, box, devices: int, radius_factor: float,
                  margin: float = HALO_MARGIN) -> int:
    """The fewest halo rows that let every device see every particle within ``margin``
    search radii (``radius_factor`` max h) of its own, for particles in slab order.

    Args: positions (N, ndim) in the order of `spatial_order`; smoothing_length (N,); box;
        devices D (N divisible by D); radius_factor: the search radius over h; margin.

    Returns: H (1 <= H <= N / 2D), rounded up to a multiple of 8 where that fits.

    Raises: ValueError where no H fits (slabs thinner than the search radius: fewer
        devices, or more particles per device, are needed).
    """
    x0 = np.asarray(positions)[:, 0]
    n_own = x0.shape[0] // devices
    radius = margin * radius_factor * float(np.max(np.asarray(smoothing_length)))
    length, periodic = float(np.asarray(box.size)[0]), bool(box.periodic[0])
    top = n_own // 2
    if top < 1 or _shortfall(x0, devices, top, length, periodic, radius) > 0:
        raise ValueError(
            f"devices: {devices} slabs of {n_own} particles are too thin for halos of "
            f"{margin:g} search radii ({radius:.3g}) along axis 0; use fewer devices")
    lo, hi = 0, top  # shortfall(hi) <= 0 < shortfall(lo) (no halo: the neighbours unseen)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if _shortfall(x0, devices, mid, length, periodic, radius) > 0:
            lo = mid
        else:
            hi = mid
    return min(-(-hi // 8) * 8, top)


def window_for(positions, box, devices: int, halo: int, radius: float) -> float:
    """The fraction of axis 0 that each device's neighbour grid spans
    (`jspmhd._halo.SlabRows.local_grid`): the widest stretch of axis 0 that a device's rows
    (its own and its halos) cover, plus a search radius at either end for drift, over the
    box's length (at most 1).

    Args: positions (N, ndim) in slab order; box; devices D; halo: the halo rows H; radius:
        the search radius. Returns: a float in (0, 1].
    """
    x0 = np.asarray(positions, np.float64)[:, 0]
    n = x0.shape[0]
    n_own = n // devices
    length, periodic = float(np.asarray(box.size)[0]), bool(box.periodic[0])
    widest = 0.0
    for d in range(devices):
        rows = np.arange(d * n_own - halo, (d + 1) * n_own + halo)
        if not periodic:
            rows = rows[(rows >= 0) & (rows < n)]
        # (the extent of all the rows; on a periodic axis within half a box of their middle
        # row, the device's middle own particle, as on the device)
        lo, hi = spans(x0[rows % n], 0, length, periodic)[:2]
        widest = max(widest, float(hi - lo))
    return min(1.0, (widest + 2.0 * radius) / length)


def take_rows(tree, order, n: int):
    """Every array of ``tree`` with leading axis ``n`` taken in ``order`` (``a[order]``;
    numpy or jax arrays, also under a trace), everything else as it is."""
    return jax.tree.map(lambda a: a[order] if np.ndim(a) and a.shape[0] == n else a, tree)


def decompose(particles, config, devices, halo_rows: int | None = None, ids=None,
              window: float | None = None):
    """Particles and config of a slab decomposition over ``devices``: the particles sorted
    (`spatial_order`) and sharded (`shard_particles`), the config with its
    ``decomposition`` (`SlabDecomposition`, halos from `halo_rows_for`).

    Args: particles; config (``config.neighbours`` set); devices: as in `particle_mesh`;
        halo_rows: the halos so far: kept where they are at least the rows needed now
            (a re-sort then needs no new compile), else grown to 1.25 times those.
        ids: (N,) the particles' ids, which order the particles of one cell (default: the
            index).
        window: the grids' span so far (`SlabDecomposition.window`): kept where it is at
            least what is needed now, else grown to 1.25 times that.

    Returns: (particles, config, order): ``order`` (N,) the permutation applied
        (``particles_sorted = particles[order]``). A `jspmhd.simulate` on them reports
        ``overflow`` where a particle drifts out of the halos' reach (``neighbour_stats``
        ``max_halo_shortfall`` > 0): decompose its state again (`jspmhd.run` does that).
    """
    mesh = particle_mesh(devices)
    count = int(mesh.devices.size)
    host = to_host(particles)
    cap = config.neighbours
    radius = cap.radius_factor * float(np.max(host.h))
    order = spatial_order(host.x, config.box, radius, ids)
    n = int(host.x.shape[0])
    sorted_ = take_rows(host, order, n)
    if count == 1:
        return shard_particles(sorted_, mesh), config, order
    if n % count:
        raise ValueError(f"devices: {n} particles do not split evenly over {count} devices; "
                         f"use a device count that divides {n}")
    for margin in _MARGINS:  # the widest margin that fits (thin slabs: re-sorted more often)
        try:
            halo = halo_rows_for(sorted_.x, sorted_.h, config.box, count, cap.radius_factor,
                                 margin)
            break
        except ValueError:
            if margin == _MARGINS[-1]:
                raise
    if halo_rows is not None:  # never fewer (no recompile), and room to grow
        halo = (halo_rows if halo_rows >= halo
                else min(-(-int(_HALO_GROWTH * halo) // 8) * 8, n // count // 2))
    span = window_for(sorted_.x, config.box, count, halo, radius)
    if window is not None:  # as the halos: never less, and room to grow
        span = window if window >= span else min(1.0, _HALO_GROWTH * span)
    config = config.replace(decomposition=SlabDecomposition(
        mesh, halo, sort_cells(config.box, radius), span))
    return shard_particles(sorted_, mesh), config, order
