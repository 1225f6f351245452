"""Data parallelism over every device of every process: one 1-D mesh, the leading axis split on it.

The same code runs on one CPU, on ``--xla_force_host_platform_device_count=4`` fake CPU
devices, on several GPUs, or on N processes joined by ``occam_jax.distributed``: a host
pytree (the same on every process) is padded to a fixed size that is a multiple of the global
device count, each process places only the rows of its own devices
(``jax.make_array_from_callback``), every device runs the function on its own rows (a
``shard_map``), and the result is gathered back to host numpy on every process.

    out = map_sharded(fn, batch)             # fn: jitted, maps a leading-axis batch
    out = map_sharded(fn, part, size=256)    # pad every chunk to 256 rows: one compile
    out = map_sharded(g, part, size=256, shared=adapter)   # g(adapter, part), adapter replicated

Each row runs the same per-row program as in a one-process run, so the numbers agree bit for
bit (``tests/test_distributed.py``) as long as that program does not round differently at
another batch size.  XLA's CPU reductions can: ``jnp.sum`` over a small axis may add in another
order once a device holds more rows, and chaotic simulators amplify that last bit (the race
car therefore sums its four wheels in a fixed order).  Elementwise math, gathers and exact
reductions (min, max, any) do not depend on the batch size.

Why a ``shard_map`` rather than letting ``jit`` partition the batched program: a vmapped
``while_loop`` (MJX's constraint solver, the race car's segment) runs until every row of the batch
is done, so once the batch is split, ``jit``'s partitioner all-reduces the loop's condition over
the devices at every iteration, and each device waits for the other's slowest row at every physics
step.  Under ``shard_map`` each device loops over its own rows alone: a 120-run quadruped evaluation
on two CPU devices runs 1.5-1.8x faster (``sims/quadruped/NOTES.md``, "Evaluation speed and batch
size").  The per-row arithmetic is the same, but XLA may fuse it differently: the evaluations and the
quadruped's, race car's and Hartmann's datasets gave the same bits as before, the quadrotor's dataset
did not (its chaotic flights amplify last-bit differences; ``docs/results.md``).
"""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def batch_mesh() -> Mesh:
    """A 1-D mesh over all devices of all processes (``jax.devices()``), axis ``"batch"``."""
    return Mesh(np.asarray(jax.devices()), (AXIS,))


def padded_size(n: int, size: int | None = None) -> int:
    """Rows after padding: ``max(n, size)`` rounded up to a multiple of the global device count."""
    if n < 1:
        raise ValueError(f"need at least one row, got {n}")
    if size is not None and size < n:
        raise ValueError(f"size={size} is smaller than the batch ({n} rows)")
    d = jax.device_count()
    m = n if size is None else size
    return -(-m // d) * d


def pad_leading(tree, multiple: int, size: int | None = None):
    """Pad every leaf's leading axis by repeating its last row, to ``size`` (if given) rounded
    up to a multiple of ``multiple``; returns (tree, original n)."""
    leaves = jax.tree.leaves(tree)
    n = leaves[0].shape[0]
    if any(x.shape[0] != n for x in leaves):
        raise ValueError(f"leaves disagree on the leading axis: {[x.shape for x in leaves]}")
    target = -(-(n if size is None else max(n, size)) // multiple) * multiple
    pad = target - n
    if pad == 0:
        return tree, n
    return jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], pad, axis=0)], axis=0), tree), n


def shard_leading(tree, size: int | None = None):
    """Place a host pytree with its leading axis split over all devices of all processes;
    returns (tree of global jax.Arrays, original n).  Every process passes the same values;
    each one transfers only the rows of its own devices."""
    mesh = batch_mesh()
    tree = jax.tree.map(np.asarray, tree)
    tree, n = pad_leading(tree, mesh.devices.size, size)
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))

    def place(x):
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(place, tree), n


def replicate(tree):
    """Place a host pytree (e.g. a model or an adapter) whole on every device of every process.
    A no-op on one device, and for leaves already placed so (a tree replicated once and passed to
    many calls)."""
    if jax.device_count() == 1:
        return tree
    sharding = NamedSharding(batch_mesh(), PartitionSpec())

    def place(x):
        if isinstance(x, jax.Array) and x.sharding.is_equivalent_to(sharding, x.ndim):
            return x
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(place, tree)


def gather(tree):
    """Global jax.Arrays -> host numpy arrays, complete on every process."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), tree)


_PER_DEVICE: dict = {}  # (fn, with_shared, device ids) -> jitted shard_map of fn


def per_device(fn, with_shared: bool = False):
    """``fn`` (batched over the leading axis) as one jitted program in which every device of the
    batch mesh maps its own rows, with no cross-device step: ``shard_map`` with the batch split
    on the mesh axis and, when ``with_shared``, a first argument replicated.  One device: ``fn``
    itself, as is a program that ``per_device`` made already.  Cached per (fn, with_shared,
    devices), so repeated calls compile once."""
    if jax.device_count() == 1 or any(fn is made for made in _PER_DEVICE.values()):
        return fn
    key = (fn, with_shared, tuple(d.id for d in jax.devices()))
    if key not in _PER_DEVICE:
        rows = PartitionSpec(AXIS)
        # check_vma=False: the systems' loops start from per-device constants (no cross-device values)
        _PER_DEVICE[key] = jax.jit(jax.shard_map(fn, mesh=batch_mesh(), in_specs=(PartitionSpec(), rows) if
                                                 with_shared else rows, out_specs=rows, check_vma=False))
    return _PER_DEVICE[key]


def map_sharded(fn, tree, size: int | None = None, shared=None):
    """Apply a batched (leading-axis) jitted ``fn`` to ``tree`` sharded over all devices.

    tree: host pytree, leading axis n (identical on every process in a multi-process run);
    size: pad to this many rows (>= n) so that calls with different n compile once; the
    padding is rounded up to a multiple of the global device count either way;
    shared: optional pytree (a model, an adapter) replicated on every device and passed
    first: ``fn(shared, tree)``.  Pass arrays a jitted ``fn`` needs this way, not by closure
    over device arrays, so they are on the mesh in a multi-process run.
    Returns host numpy arrays with the padding removed, on every process.
    """
    placed, n = shard_leading(tree, size)
    local = per_device(fn, with_shared=shared is not None)
    out = local(placed) if shared is None else local(replicate(shared), placed)
    out = gather(out)
    return jax.tree.map(lambda x: x[:n], out)
