"""Device mesh, FSDP-style parameter sharding and batch sharding.

One code path for 1 CPU, 1 GPU, many GPUs and many hosts: a 2-D mesh with axes
``("data", "fsdp")``. The batch is split over both axes; every parameter (and optimizer
state leaf) at least ``min_shard_size`` elements large is split over ``fsdp`` along its
largest axis that the fsdp size divides; the rest is replicated. With ``fsdp=1`` this is
plain data parallelism; XLA inserts the all-gathers and reduce-scatters.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXES = ("data", "fsdp")
DEFAULT_MIN_SHARD_SIZE = 2**18  # elements; small leaves are cheaper replicated


def maybe_initialize_distributed() -> bool:
    """Calls `jax.distributed.initialize()` when a multi-host environment is declared.

    Recognised: ``JAX_COORDINATOR_ADDRESS`` (with ``JAX_NUM_PROCESSES``/``JAX_PROCESS_ID``),
    or SLURM / Open MPI variables that JAX detects itself. Returns True if it initialised.
    """
    declared = "JAX_COORDINATOR_ADDRESS" in os.environ or (
        int(os.environ.get("SLURM_NTASKS", "1")) > 1
        or int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
    )
    if not declared:
        return False
    kwargs = {}
    if "JAX_COORDINATOR_ADDRESS" in os.environ:
        kwargs = {
            "coordinator_address": os.environ["JAX_COORDINATOR_ADDRESS"],
            "num_processes": int(os.environ.get("JAX_NUM_PROCESSES", "1")),
            "process_id": int(os.environ.get("JAX_PROCESS_ID", "0")),
        }
    jax.distributed.initialize(**kwargs)
    return True


def make_mesh(fsdp: int = 1, devices=None) -> Mesh:
    """A ("data", "fsdp") mesh over all devices (``fsdp=-1``: all devices on fsdp).

    Raises:
      ValueError: if the device count is not divisible by ``fsdp``.
    """
    devices = np.asarray(jax.devices() if devices is None else devices)
    count = devices.size
    fsdp = count if fsdp == -1 else fsdp
    if fsdp < 1 or count % fsdp:
        raise ValueError(f"fsdp={fsdp} must divide the device count {count}")
    return Mesh(devices.reshape(count // fsdp, fsdp), DATA_AXES)


def _leaf_spec(shape, fsdp_size: int, min_size: int) -> P:
    if fsdp_size == 1 or int(np.prod(shape, dtype=np.int64)) < min_size:
        return P()
    for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
        if shape[axis] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[axis] = "fsdp"
            return P(*spec)
    return P()


def tree_shardings(tree, mesh: Mesh, min_shard_size: int = DEFAULT_MIN_SHARD_SIZE):
    """NamedShardings for a pytree of arrays or ShapeDtypeStructs (params, optimizer state)."""
    fsdp_size = mesh.shape["fsdp"]
    return jax.tree.map(
        lambda x: NamedSharding(mesh, _leaf_spec(np.shape(x), fsdp_size, min_shard_size)), tree
    )


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over every device."""
    return NamedSharding(mesh, P(DATA_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def global_batch_from_local(batch, mesh: Mesh):
    """Places this process's share of a global batch (numpy pytree) onto the mesh.

    Every array's leading axis is the batch axis; non-array leaves are dropped by the caller.
    """
    sharding = batch_sharding(mesh)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def describe(tree_sh) -> dict[str, str]:
    """Path -> PartitionSpec string, for a sharding layout dump."""
    flat = jax.tree_util.tree_flatten_with_path(tree_sh)[0]
    return {jax.tree_util.keystr(path): str(s.spec) for path, s in flat}
