"""Mesh, logical-axis rules and multi-host set-up (one rules table maps every logical axis to the mesh).

Logical axes come from model/params.py (`logical_axes(cfg)`); this module maps them to the mesh axes
(data, fsdp, tensor). Params and optimizer state are FSDP-sharded on `embed`; heads / kv_heads / mlp / vocab go
to `tensor`; the batch is split over (data, fsdp). A dimension that does not divide by its mesh axes, or whose
mesh axis is already used by another dimension of the same array, is replicated instead (tiny configs, GQA
kv_heads smaller than the tensor axis).
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import jax
import numpy as np
from jax.experimental import mesh_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from streamvln_jax.config import MeshConfig, ModelConfig
from streamvln_jax.errors import UserError

MESH_AXES = ("data", "fsdp", "tensor")
BATCH_AXES = ("data", "fsdp")

# logical axis -> mesh axes (a tuple shards one dim over several mesh axes).
RULES: dict[str, tuple[str, ...]] = {
    "batch": BATCH_AXES,
    "embed": ("fsdp",),
    "heads": ("tensor",),
    "kv_heads": ("tensor",),
    "mlp": ("tensor",),
    "vocab": ("tensor",),
    "head_dim": (),
    "layers": (),
    "seq": (),
    "frames": (),
}


def mesh_shape(mesh_cfg: MeshConfig, device_count: int) -> tuple[int, int, int]:
    """(data, fsdp, tensor) sizes; at most one -1, which takes the remaining devices."""
    sizes = [mesh_cfg.data, mesh_cfg.fsdp, mesh_cfg.tensor]
    if sizes.count(-1) > 1:
        raise UserError(f"mesh: at most one of data/fsdp/tensor may be -1, got {sizes}")
    if any(s == 0 or s < -1 for s in sizes):
        raise UserError(f"mesh: sizes must be positive or -1, got {sizes}")
    known = int(np.prod([s for s in sizes if s != -1]))
    if -1 in sizes:
        if device_count % known:
            raise UserError(f"mesh: {device_count} devices do not divide by the fixed axes {sizes}")
        sizes[sizes.index(-1)] = device_count // known
    if int(np.prod(sizes)) != device_count:
        raise UserError(f"mesh: data*fsdp*tensor = {int(np.prod(sizes))} but there are {device_count} devices")
    return tuple(sizes)


def make_mesh(mesh_cfg: MeshConfig, devices: Sequence[jax.Device] | None = None) -> Mesh:
    devices = list(jax.devices() if devices is None else devices)
    shape = mesh_shape(mesh_cfg, len(devices))
    try:
        array = mesh_utils.create_device_mesh(shape, devices)
    except (ValueError, AssertionError, NotImplementedError):
        array = np.asarray(devices, dtype=object).reshape(shape)  # CPU / odd topologies
    return Mesh(array, MESH_AXES)


def axis_size(mesh: Mesh, axes: Sequence[str]) -> int:
    return int(np.prod([mesh.shape[a] for a in axes])) if axes else 1


def spec_for(shape: Sequence[int], axes: Sequence[str | None], mesh: Mesh) -> P:
    """PartitionSpec of one array from its logical axes, dropping rules that do not fit."""
    used: set[str] = set()
    out = []
    for dim, name in zip(shape, axes):
        mesh_axes = tuple(a for a in RULES.get(name, ()) if mesh.shape[a] > 1) if name else ()
        if not mesh_axes or used & set(mesh_axes) or dim % axis_size(mesh, mesh_axes):
            out.append(None)
            continue
        used.update(mesh_axes)
        out.append(mesh_axes[0] if len(mesh_axes) == 1 else mesh_axes)
    return P(*out)


def param_shardings(model_cfg: ModelConfig, mesh: Mesh) -> dict:
    from streamvln_jax.model.params import ParamSpec, param_specs

    return jax.tree.map(lambda s: NamedSharding(mesh, spec_for(s.shape, s.axes, mesh)), param_specs(model_cfg),
                        is_leaf=lambda x: isinstance(x, ParamSpec))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def fitted_sharding(mesh: Mesh, shape: Sequence[int], axes: Sequence[str | None]) -> NamedSharding:
    """The sharding of one array from its logical axes (`spec_for`: a rule that does not fit is dropped)."""
    return NamedSharding(mesh, spec_for(shape, axes, mesh))


def rows_sharding(mesh: Mesh, shape: Sequence[int]) -> NamedSharding:
    """Per-row arrays (agent state fields, pixels, depth, poses): rows over (data, fsdp) when they divide."""
    return fitted_sharding(mesh, shape, ("batch",) + (None,) * (len(shape) - 1))


def batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
    """Leading (batch) dim over (data, fsdp), the rest replicated."""
    return NamedSharding(mesh, P(BATCH_AXES, *([None] * (ndim - 1))))


def batch_shardings(mesh: Mesh, batch: dict) -> dict:
    return {k: batch_sharding(mesh, np.ndim(v)) for k, v in batch.items()}


def data_parallel_size(mesh: Mesh) -> int:
    return axis_size(mesh, BATCH_AXES)


def global_batch(mesh: Mesh, local_batch: dict[str, np.ndarray]) -> dict[str, jax.Array]:
    """Assemble the global batch from this process's rows (multi-host: each process loads its own shard)."""
    out = {}
    for key, value in local_batch.items():
        value = np.asarray(value)
        sharding = batch_sharding(mesh, value.ndim)
        global_shape = (value.shape[0] * jax.process_count(), *value.shape[1:])
        out[key] = jax.make_array_from_process_local_data(sharding, value, global_shape)
    return out


def _launched_by_cluster() -> bool:
    """SLURM with several tasks, or a multi-worker TPU VM: jax.distributed detects the rest itself."""
    if int(os.environ.get("SLURM_NTASKS", "1")) > 1:
        return True
    hosts = os.environ.get("TPU_WORKER_HOSTNAMES", "")
    return "," in hosts


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, auto: bool = False) -> bool:
    """Start multi-host JAX when needed. Explicit arguments win (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES,
    JAX_PROCESS_ID); under SLURM with several tasks, or with `auto` (TPU VM pods, whose workers learn their
    place from the metadata server, not the environment), `jax.distributed.initialize()` discovers them.
    Returns True when running multi-process. Must run before any other JAX call touches the devices."""
    coordinator_address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    if coordinator_address:
        if num_processes is None or process_id is None:
            raise UserError("multi-host: a coordinator address needs --num-processes and --process-id too")
        jax.distributed.initialize(coordinator_address, num_processes, process_id)
        return True
    if auto or _launched_by_cluster():
        jax.distributed.initialize()
        return True
    return False


def describe_process() -> str:
    """This process's place in the job: index, count, host, its devices among all."""
    import socket

    local = [d.id for d in jax.local_devices()]
    return (f"process {jax.process_index()} of {jax.process_count()} on {socket.gethostname()}: "
            f"{jax.local_device_count()} local {jax.default_backend()} devices {local} of {jax.device_count()}")


def describe(mesh: Mesh) -> str:
    return " x ".join(f"{name}={size}" for name, size in mesh.shape.items()) + f" ({mesh.devices.size} devices)"


def shard_tree(tree: Any, shardings: Any) -> Any:
    return jax.tree.map(lambda x, s: jax.device_put(x, s), tree, shardings)
