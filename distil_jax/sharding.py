"""Scaling out: the training minibatch sharded over every JAX device (``jax.sharding``).

The closed-loop trajectories of a minibatch are independent, so the batch axis is split over a
one-axis device :class:`~jax.sharding.Mesh` (axis name ``"batch"``) and everything else — the
policy, the optimiser state, the plant — is replicated. The training code is unchanged:
``jax.jit`` compiles the same program for sharded inputs (computation follows data), XLA runs
each device's share of the solves on that device and inserts the all-reduces the batch mean and
the solver loop's stopping test need. (``shard_map`` around ``diffeqsolve`` with gradients is
not used: diffrax #765.)

Use::

    from distil_jax import sharding, training
    mesh = sharding.batch_mesh()                         # all devices, e.g. 8 GPUs
    spec = training.LossSpec(20.0, solver=SolverOptions(batching="vmap"))
    (loss, (J, ok)), grads = sharding.loss_and_grad(policy, plant, (z0s, noises, ds), spec,
                                                    mesh=mesh)

The minibatch size must be a multiple of the number of devices (a ``ValueError`` says so).

**Several GPUs on one host.** Install ``jax[cuda12]``; ``jax.devices()`` lists the GPUs and
:func:`batch_mesh` uses them all (or pass ``devices=``). Float64 works on GPUs, slower than float32.

**Several hosts.** Start the same program on every host and call, before any other JAX call::

    jax.distributed.initialize(coordinator_address="host0:1234", num_processes=N, process_id=i)

(on SLURM, Open MPI and TPU pods the arguments are detected: ``jax.distributed.initialize()``).
``jax.devices()`` then lists the devices of all hosts and :func:`batch_mesh` spans them. Every
process passes its *own* slice of the batch (its ``B / N`` rows, e.g. drawn with its own key) to
:func:`shard_batch`, which assembles the global array with
:func:`jax.make_array_from_process_local_data`; replicated values (policy, optimiser state)
must be identical on every process (same seed). Results are global arrays; the loss and the
replicated parameters can be read on any process.

**Batching mode.** Sharded, prefer ``SolverOptions(batching="vmap")`` (every member its own
steps) to the single-device default ``"joint"``: a joint batch shares one error norm over all
members, which sharded means a cross-device reduction inside every solver step
(``benchmarks/bench_sharding.py`` measures both).

**Forcing devices on a CPU**: ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` must be set
before JAX is imported. It gives the same results to round-off (tested) and is for testing the
multi-device path; to use a CPU's cores for training, split the minibatch over processes
(:mod:`distil_jax.parallel`, ``distil-jax train --processes N``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import _numerics  # noqa: F401  (float64)

__all__ = [
    "BATCH_AXIS",
    "batch_mesh",
    "batch_sharding",
    "replicated_sharding",
    "sharded_train_step",
    "shard_batch",
    "replicate",
    "loss_and_grad",
]

BATCH_AXIS = "batch"


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A one-axis mesh named ``"batch"`` over ``devices`` (default: all devices, all hosts)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("batch_mesh needs at least one device.")
    return Mesh(np.array(devs), (BATCH_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh's ``"batch"`` axis, other axes whole."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec())


def _check_divisible(leaves, n_global: int, mesh: Mesh) -> None:
    n_dev = mesh.devices.size
    sizes = {np.shape(a)[0] if np.ndim(a) else None for a in leaves}
    if None in sizes or len(sizes) != 1:
        raise ValueError(
            "shard_batch needs every leaf to have the same leading (batch) axis; got leading "
            f"sizes {sorted(s for s in sizes if s is not None)} and scalars={None in sizes}."
        )
    if n_global % n_dev:
        raise ValueError(
            f"the minibatch size ({n_global}) must be a multiple of the number of devices "
            f"({n_dev}) to shard it; use a batch of {n_dev * max(1, round(n_global / n_dev))}."
        )


def shard_batch(batch: Any, mesh: Mesh | None = None) -> Any:
    """Put every array leaf of ``batch`` on ``mesh`` with its leading axis split over devices.

    Single process: ``batch`` is the whole minibatch. Multi-host (``jax.distributed``): each
    process passes its local rows and gets back global arrays of ``process_count()`` times the
    rows (see the module docstring). Raises ValueError if the leading axes differ or the
    (global) batch size is not a multiple of the number of devices.
    """
    mesh = batch_mesh() if mesh is None else mesh
    leaves, treedef = jax.tree_util.tree_flatten(batch)
    sharding = batch_sharding(mesh)
    n_proc = jax.process_count()
    local = np.shape(leaves[0])[0] if leaves and np.ndim(leaves[0]) else 0
    _check_divisible(leaves, local * n_proc, mesh)
    if n_proc == 1:
        out = [jax.device_put(a, sharding) for a in leaves]
    else:
        out = [jax.make_array_from_process_local_data(sharding, np.asarray(a)) for a in leaves]
    return jax.tree_util.tree_unflatten(treedef, out)


def replicate(tree: Any, mesh: Mesh | None = None) -> Any:
    """Copy every array leaf of ``tree`` to all devices of ``mesh`` (non-arrays untouched)."""
    mesh = batch_mesh() if mesh is None else mesh
    sharding = replicated_sharding(mesh)
    return jax.tree_util.tree_map(
        lambda a: jax.device_put(a, sharding) if eqx.is_array(a) else a, tree
    )


@eqx.filter_jit
def _value_and_grad(policy, plant, batch, spec):
    from .training.step import _value_and_grad as value_and_grad

    return value_and_grad(policy, plant, batch, spec)


def loss_and_grad(policy, plant, batch, spec, *, mesh: Mesh | None = None):
    """The training loss φ and its gradient (:func:`distil_jax.training.loss`, reverse mode
    through the closed loop) of ``policy`` with the minibatch ``batch = (z0s, noises, ds)``
    sharded over ``mesh`` (default: all devices) and ``policy``, ``plant`` replicated;
    ``spec`` is the :class:`~distil_jax.training.LossSpec`.

    Returns ``((loss, (J, ok)), grads)`` as the training step computes them; ``J``/``ok`` are
    per-trajectory and stay sharded, ``loss``/``grads`` are replicated.
    """
    mesh = batch_mesh() if mesh is None else mesh
    batch = shard_batch(tuple(batch), mesh)
    return _value_and_grad(replicate(policy, mesh), replicate(plant, mesh), batch, spec)


def sharded_train_step(state, plant, batch, spec, *, mesh: Mesh | None = None):
    """One whole training step (:func:`distil_jax.training.train_step`: loss, gradient, guarded
    RMSProp update) with the minibatch ``(z0s, noises, ds)`` sharded over ``mesh`` and the
    training state and plant replicated. Returns ``(new_state, loss, info)``."""
    from .training import train_step

    mesh = batch_mesh() if mesh is None else mesh
    batch = shard_batch(tuple(batch), mesh)
    return train_step(replicate(state, mesh), replicate(plant, mesh), batch, spec)
