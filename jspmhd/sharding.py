"""Runs over several devices and hosts: the particle axis sharded over a 1D device mesh.

Every per-particle array of a state (leading axis N: positions, velocities, B/rho, ...) is
split into equal contiguous blocks over the devices of a `jax.sharding.Mesh` with one axis,
``"particles"``; everything else (scalars, the config's float leaves) is replicated. The step
is the single-device code unchanged: XLA's SPMD partitioner partitions each compiled program
along that axis, so that each device solves h and sums the pair terms of its own particles,
and the per-particle fields of the other devices' particles that its neighbour rows need
reach it by the collectives XLA inserts (all-gathers of those fields: the halo is the whole
state). A sharded run therefore equals the single-device run to round-off: the per-particle
arithmetic is the same, only global sums (energies, momenta) add in another order, and the
time step, a minimum, is exact.

Several hosts: call `initialize` (``jax.distributed.initialize``; the coordinator address,
process count and id come from its arguments, the ``JAX_COORDINATOR_ADDRESS`` /
``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` environment variables or a SLURM job) in every
process before anything else touches JAX; every process builds the same initial state, the
mesh spans the devices of all processes, and process 0 writes the files (`to_host` gathers
the shards).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["PARTICLE_AXIS", "initialize", "is_main_process", "particle_mesh",
           "shard_particles", "to_host"]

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
