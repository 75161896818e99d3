"""Blocks of rows per device: the one pattern the all-pairs kernels are sharded with.

A kernel's output rows are cut into equal contiguous blocks, one per device of a `jax.sharding.Mesh` (all of
its axes together), and each device computes its block with the single-device kernel under `jax.shard_map`;
what every block needs from the other operand is replicated. The result is one global `jax.Array`, sharded by
rows when the devices divide its row count (see `unblock_rows`), so it works unchanged across hosts once
`jax.distributed.initialize()` has been called.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P


def device_count(mesh: Mesh | None) -> int:
    """How many row blocks a kernel cuts its rows into: the mesh's size, or 1 without a mesh."""
    if mesh is None:
        return 1
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a jax.sharding.Mesh or None, got {type(mesh).__name__}")
    return mesh.size


def row_blocks(x: jax.Array, count: int, stride: int, length: int) -> jax.Array:
    """Overlapping blocks `x[d * stride : d * stride + length]` for `d < count`, stacked on a new first axis.

    Blocks overlap when `length > stride`: a windowed kernel needs the frames after its last row (a halo).
    """
    if count == 1:
        return x[None, :length]
    index = stride * jnp.arange(count)[:, None] + jnp.arange(length)[None, :]
    return x[index]


def _auto(mesh: Mesh) -> Mesh:
    # Auto axes whatever the mesh says (jax.make_mesh defaults to Explicit): Explicit sharding rejects
    # row counts that the devices do not divide, and the kernels pad their blocks and then cut the padding off.
    return Mesh(mesh.devices, mesh.axis_names, axis_types=(AxisType.Auto,) * len(mesh.axis_names))


def unblock_rows(tree, mesh: Mesh | None, rows: int, cols: int | None = None):
    """Merge `map_row_blocks`' blocks into the first `rows` rows (and `cols` columns).

    The result stays sharded by rows when the devices divide `rows`. Otherwise no `jax.Array` can hold it
    sharded (JAX shards evenly only), and XLA gathers the whole result onto every device, and every host.
    """

    def merge(t):
        t = t.reshape((-1,) + t.shape[2:])[:rows]
        t = t if cols is None else t[:, :cols]
        if mesh is None or rows % mesh.size:
            return t
        mesh_auto = _auto(mesh)
        return jax.lax.with_sharding_constraint(t, NamedSharding(mesh_auto, P(mesh_auto.axis_names)))

    return jax.tree.map(merge, tree)


def map_row_blocks(fn: Callable, mesh: Mesh | None, blocked: tuple, shared: tuple):
    """Run `fn(*blocks, *shared)` on every device's row block.

    **Arguments:**

    - `fn`: the single-device kernel; returns a pytree of arrays whose first axis runs over the block's rows.
    - `mesh`: the devices (all axes are used for rows), or `None` for one block on the default device.
    - `blocked`: pytrees of arrays with a leading axis of length `device_count(mesh)`, block `d` going to device `d`.
    - `shared`: pytrees of arrays every block needs whole (replicated).

    **Returns:**

    `fn`'s pytree with each leaf stacked over blocks (leading axis `device_count(mesh)`), sharded by block.
    """

    def per_block(blocked, shared):
        out = fn(*jax.tree.map(lambda x: x[0], blocked), *shared)
        return jax.tree.map(lambda y: y[None], out)

    if mesh is None:
        return per_block(blocked, shared)
    mesh = _auto(mesh)
    rows = P(mesh.axis_names)
    return jax.shard_map(per_block, mesh=mesh, in_specs=(rows, P()), out_specs=rows, check_vma=False)(
        blocked, shared
    )
