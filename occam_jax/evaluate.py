"""Online evaluation: one episode is a ``lax.scan`` over trials; a whole test set is one vmapped call.

Episode: start the system, run one initial segment with the nominal gains (it produces the first
context; a crash there is a *launch failure*), then for each trial: propose gains, run them for
one segment reset-free, score the result, observe it.  A crash ends the run: later trials are
still simulated for static shapes but marked ``alive=False`` and never observed.

Shapes for ``T`` trials: gains (T, G) raw, metrics (T, M) raw, reward (T,) = r . y_scaled,
predicted / predicted_std (T,), crashed / alive (T,) bool, weights (T, B) belief mean before the
trial (zeros (T, 0) for adapters without a belief).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.model import Scalers
from occam_jax.sharding import map_sharded
from occam_jax.system import System


class Episode(NamedTuple):
    gains: jax.Array
    metrics: jax.Array
    reward: jax.Array
    predicted: jax.Array
    predicted_std: jax.Array
    crashed: jax.Array
    alive: jax.Array
    weights: jax.Array
    launched: jax.Array  # () bool: the initial segment did not crash


def reward_of(system: System, scalers: Scalers, metrics_raw):
    """J = r . standard-scaled inverted metrics; (..., M) -> (...)."""
    y = scalers.scale_metrics(system.invert(metrics_raw))
    return y @ jnp.asarray(system.cost_weights, y.dtype)


def run_episode(system: System, adapter, scalers: Scalers, n_trials: int, params, task, key,
                param_schedule=None) -> Episode:
    """One robot's full online adaptation.  ``param_schedule`` (T, P) optionally changes the
    physical parameters per trial (e.g. a drifting friction); otherwise ``params`` (P,) is fixed."""
    k_init, k_seg0, k_adapter, k_loop = jax.random.split(key, 4)
    state = system.init_state(params, task, k_init)
    nominal = jnp.asarray(system.nominal_gains, jnp.float32)
    first = system.run_initial(params, nominal, task, state, k_seg0)
    a_state = adapter.init(first.context, k_adapter)
    schedule = jnp.broadcast_to(params, (n_trials,) + params.shape) if param_schedule is None else param_schedule

    def trial(carry, inputs):
        sim, context, a_state, alive = carry
        key, theta = inputs
        k_p, k_s, k_o = jax.random.split(key, 3)
        weights = a_state.belief.mean if hasattr(a_state, "belief") else jnp.zeros((0,))
        g_unit, a_state, info = adapter.propose(a_state, context, k_p)
        gains = system.gains.denormalise(g_unit)
        seg = system.run_segment(theta, gains, task, sim, k_s)
        y = scalers.scale_metrics(system.invert(seg.metrics))
        ok = alive & ~seg.crashed
        a_state = adapter.observe(a_state, g_unit, y, ok, k_o)
        out = (gains, seg.metrics, y @ jnp.asarray(system.cost_weights, y.dtype), info.mean_reward, info.std_reward,
               alive & seg.crashed, alive, weights)
        return (seg.state, seg.context, a_state, ok), out

    init = (first.state, first.context, a_state, ~first.crashed)
    _, outs = jax.lax.scan(trial, init, (jax.random.split(k_loop, n_trials), schedule))
    return Episode(*outs, launched=~first.crashed)


def evaluate(system: System, adapter, scalers: Scalers, params, tasks, seeds, n_trials: int,
             chunk: int = 256, progress: bool = True, desc: str = "eval", param_schedules=None) -> Episode:
    """Every (run, seed) pair of a test set in vmapped, device-sharded calls.

    params (R, P) and tasks (pytree with leading axis R) pair up into R runs; seeds (S,) ints.
    param_schedules (R, T, P) optional.  Returns an Episode of numpy arrays shaped (R, S, ...).
    """
    from tqdm.auto import tqdm

    params = np.asarray(params, np.float32)
    R, S = params.shape[0], len(seeds)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    rep = lambda x: np.repeat(np.asarray(x), S, axis=0)  # noqa: E731
    batch = dict(
        params=rep(params),
        task=jax.tree.map(rep, tasks),
        key=np.tile(np.asarray(keys), (R, 1)),
    )
    if param_schedules is not None:
        batch["schedule"] = rep(param_schedules)

    def one(b):
        return run_episode(system, adapter, scalers, n_trials, b["params"], b["task"], b["key"], b.get("schedule"))

    fn = jax.jit(jax.vmap(one))
    n = R * S
    parts = []
    with tqdm(total=n, desc=desc, unit="run", disable=not progress) as bar:
        for start in range(0, n, chunk):
            part = jax.tree.map(lambda x: x[start : start + chunk], batch)
            parts.append(map_sharded(fn, part))
            bar.update(len(part["params"]))
    out = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    return jax.tree.map(lambda x: x.reshape((R, S) + x.shape[1:]), out)
