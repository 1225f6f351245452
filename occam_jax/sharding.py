"""Data parallelism over all visible devices: one 1-D mesh, the leading batch axis split on it.

The same code runs on one CPU, on ``--xla_force_host_platform_device_count=4`` fake CPU
devices, or on several GPUs: arrays are padded to a multiple of the device count, placed with
a ``NamedSharding`` over the ``"batch"`` axis, and jitted functions follow the placement.
"""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def batch_mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), ("batch",))


def pad_leading(tree, multiple: int):
    """Pad the leading axis of every leaf (by repeating its last row) to a multiple; returns (tree, n)."""
    leaves = jax.tree.leaves(tree)
    n = leaves[0].shape[0]
    pad = (-n) % multiple
    if pad == 0:
        return tree, n
    return jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], pad, axis=0)], axis=0), tree), n


def shard_leading(tree):
    """Place a pytree with its leading axis split over all devices; returns (tree, original n)."""
    mesh = batch_mesh()
    tree = jax.tree.map(np.asarray, tree)
    tree, n = pad_leading(tree, mesh.devices.size)
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    return jax.device_put(tree, sharding), n


def map_sharded(fn, tree):
    """Apply a batched (leading-axis) jitted ``fn`` to ``tree`` sharded over all devices.

    Returns host numpy arrays with the padding removed.
    """
    placed, n = shard_leading(tree)
    out = fn(placed)
    return jax.tree.map(lambda x: np.asarray(x)[:n], out)
