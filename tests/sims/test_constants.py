"""Cached JAX constants first built inside a ``shard_map`` stay usable under another mesh
(the dataset stage and the evaluation stage of one ``paper`` / ``all`` process)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec

from occam_jax.sharding import AXIS, batch_mesh, map_sharded
from sims.constants import cached_constant


def _inside_shard_map(fn):
    """Run ``fn(x)`` inside a jitted shard_map over the batch mesh, as the dataset generator does."""
    spec = PartitionSpec(AXIS)
    n = jax.device_count()
    return jax.jit(jax.shard_map(fn, mesh=batch_mesh(), in_specs=spec, out_specs=spec, check_vma=False))(jnp.ones(n))


def _build(cache):
    @cache
    def doubled(n: int):
        with jax.ensure_compile_time_eval():
            return jnp.arange(float(n)) * 2.0

    return doubled


def test_a_plain_cached_constant_built_in_a_shard_map_fails_later_and_cached_constant_does_not():
    plain = _build(functools.lru_cache(maxsize=None))
    _inside_shard_map(lambda x: x * plain(3).sum())
    with pytest.raises(ValueError, match="[Mm]esh"):  # the failure this module exists for
        map_sharded(jax.jit(jax.vmap(lambda x: x + plain(3))), np.ones((2, 3), np.float32))
    safe = _build(cached_constant)
    _inside_shard_map(lambda x: x * safe(3).sum())
    out = map_sharded(jax.jit(jax.vmap(lambda x: x + safe(3))), np.ones((2, 3), np.float32))
    np.testing.assert_array_equal(out, 1.0 + np.array([[0.0, 2.0, 4.0]] * 2))


def _put_model_plain_cache():
    from mujoco import mjx

    from sims.quadruped import go1

    @functools.lru_cache(maxsize=None)
    def model(dt):
        with jax.ensure_compile_time_eval():
            return mjx.put_model(go1.mj_model(dt), impl="jax")

    return model


@pytest.mark.parametrize("which", ["quadruped", "quadrotor"])
def test_the_mjx_models_first_built_in_a_shard_map_serve_a_later_jit(which):
    if which == "quadruped":
        from sims.quadruped.go1 import mjx_model
        dt = 0.0045  # a model no other test builds, so its first build is the one below
    else:
        from sims.quadrotor.model import mjx_model
        dt = 0.0025

    def use(model):
        return map_sharded(jax.jit(jax.vmap(lambda x: x + model(dt).opt.impratio)), np.ones((2,), np.float32))

    plain = _put_model_plain_cache()
    _inside_shard_map(lambda x: x + plain(0.0045).opt.impratio * 0.0)
    with pytest.raises(ValueError, match="[Mm]esh"):  # put_model's option scalars carry the shard_map's mesh
        map_sharded(jax.jit(jax.vmap(lambda x: x + plain(0.0045).opt.impratio)), np.ones((2,), np.float32))
    _inside_shard_map(lambda x: x + mjx_model(dt).opt.impratio * 0.0)
    np.testing.assert_allclose(use(mjx_model), 1.0 + float(mjx_model(dt).opt.impratio), rtol=1e-6)
