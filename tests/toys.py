"""A toy system with known answers, shared by the evaluation and adapter tests."""
import dataclasses

import jax.numpy as jnp
from flax import struct

from occam_jax.model import Scalers
from occam_jax.system import Box, Context, ParamSpace, Segment, System


@dataclasses.dataclass(frozen=True)
class CountingSystem(System):
    """metric = (g - theta)^2 plus the segment count; crashes on segment ``crash_at`` (0 = initial)."""

    crash_at: int = 3

    def init_state(self, params, task, key):
        return jnp.zeros((), jnp.int32)

    def run_segment(self, params, gains, task, state, key):
        m = jnp.stack([(gains[0] - params[0]) ** 2, state.astype(jnp.float32)])
        ctx = Context(jnp.full((2, 1), state.astype(jnp.float32)), jnp.zeros((0,)))
        return Segment(m, ctx, state + 1, state == self.crash_at)


SYSTEM = CountingSystem(
    name="counting", params=ParamSpace(("theta",), Box((0.4,), (0.6,)), Box((0.0,), (1.0,))),
    gain_names=("g",), gains=Box((0.0,), (1.0,)), nominal_gains=(0.5,), metric_names=("err", "count"),
    invert_metrics=(True, False), cost_weights=(1.0, 0.0), history_length=2, history_names=("count",))
SCALERS = Scalers(jnp.zeros(1), jnp.ones(1), jnp.zeros(2), jnp.ones(2), jnp.zeros(1), jnp.full(1, 10.0),
                  jnp.zeros(()), jnp.ones(()))


@struct.dataclass
class Recorder:
    """Test wrapper: reports the wrapped adapter's data mask through ``AdaptInfo.weights``."""

    inner: object

    def init(self, context, key):
        return self.inner.init(context, key)

    def propose(self, state, context, key):
        g, state, info = self.inner.propose(state, context, key)
        return g, state, info._replace(weights=state.mask.astype(jnp.float32))

    def observe(self, *args):
        return self.inner.observe(*args)
