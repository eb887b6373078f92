"""A batch's leading axis, split over the local devices (`jax.sharding`).

`solve` shards its lanes (state x guess pairs) and `learn.closed_loop` its initial states
this way: a
1-D mesh over `jax.local_devices()` (the GPUs of a machine; on CPU one device per core, see
the package docstring), each device running `vmap` of the per-item function on its own
block, so no item's arithmetic involves another device.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

DEVICE_AXIS = "devices"
"""Name of the mesh axis that batches are split along."""


def device_mesh() -> Mesh | None:
    """The 1-D mesh over `jax.local_devices()` (axis `DEVICE_AXIS`), or `None` with a
    single local device (then nothing is sharded).

    Under `jax.distributed` these are the calling process's own devices: every process
    works on its own batches."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return None
    return Mesh(np.asarray(devices), (DEVICE_AXIS,))


def map_over_devices(mesh: Mesh | None, fn: Callable, *mapped, shared=()):
    """`eqx.filter_vmap(fn)` over the leading axis of the `mapped` pytrees' arrays, with
    the `shared` ones passed whole to every call: `fn(*items, *shared)`. With a mesh, each
    device maps its own block of the leading axis (`jax.shard_map`; `shared` replicated);
    a leading size that is not a multiple of the device count is padded with copies of the
    last item, whose results are dropped. Non-array leaves (the static parts of modules)
    are closed over, not mapped.

    `check_vma=False`: every output varies over the mapped axis (out_specs says so), and
    loops inside `fn` mix per-item values with replicated ones, which the varying-axes type
    check would otherwise reject."""
    if mesh is None:
        return eqx.filter_vmap(lambda *items: fn(*items, *shared))(*mapped)
    size = jax.tree.leaves(mapped)[0].shape[0]
    pad = -size % mesh.size
    if pad:
        mapped = jax.tree.map(
            lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if eqx.is_array(a) else a,
            mapped,
        )
    arrays, static = eqx.partition((mapped, shared), eqx.is_array)

    def block(mapped_arrays, shared_arrays):
        items, common = eqx.combine((mapped_arrays, shared_arrays), static)
        return eqx.filter_vmap(lambda *i: fn(*i, *common))(*items)

    split, whole = PartitionSpec(DEVICE_AXIS), PartitionSpec()
    sharded = jax.shard_map(
        block, mesh=mesh, in_specs=(split, whole), out_specs=split, check_vma=False
    )
    out = sharded(*arrays)
    return jax.tree.map(lambda a: a[:size], out) if pad else out


def map_device_blocks(mesh: Mesh | None, block: Callable, *arrays):
    """`block(*arrays)` on each device's own block of the leading axis of `arrays`, which
    must be a multiple of the device count (`jax.shard_map`); the whole arrays without a
    mesh. For per-device work that is not one item at a time (packing lanes, loops over
    chunks), where `map_over_devices` maps an item function."""
    if mesh is None:
        return block(*arrays)
    spec = PartitionSpec(DEVICE_AXIS)
    mapped = jax.shard_map(block, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    return mapped(*arrays)
