"""Cached JAX constants (an MJX model, a track bank) that are safe to build inside any trace."""
from __future__ import annotations

import functools

import jax
import numpy as np


def cached_constant(fn):
    """``functools.lru_cache`` for a function that builds JAX constants from hashable arguments.

    The value is computed eagerly even when first asked for inside a trace, and each of its
    arrays is placed afresh from host memory.  A value first built inside a ``shard_map`` (the
    dataset generator) would otherwise carry that map's manual mesh, and any later use under
    another mesh (the evaluation in the same process) fails with "Mesh for all inputs should
    be equal".
    """

    @functools.lru_cache(maxsize=None)
    @functools.wraps(fn)
    def cached(*args, **kwargs):
        with jax.ensure_compile_time_eval():
            value = fn(*args, **kwargs)
            return jax.tree.map(lambda x: jax.device_put(np.asarray(x)) if isinstance(x, jax.Array) else x, value)

    return cached
