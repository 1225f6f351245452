"""Online evaluation: one episode is a ``lax.scan`` over trials; a whole test set is one vmapped call.

Episode: start the system, run one initial segment with the nominal gains (it produces the first
context; a crash there is a *launch failure*), then for each trial: propose gains, run them for
one segment reset-free, score the result, observe it.  A crash ends the run: later trials are
still simulated for static shapes but marked ``alive=False`` and never observed.

Every adapter runs through the same :func:`run_episode` (``occam_jax.adapt_gains`` is the same
observe/propose pair, called one interval at a time).  The reported reward uses the system's
fixed reporting normaliser (:meth:`System.reward`), never a trained model's scalers, so the
same gains on the same test set score the same in every run.

Compilation: the batched episode is jitted once per (system, trial count, schedule or not) and
cached; the adapter is a traced pytree argument, so every seed's model and every traced search
setting re-use one program per adapter kind, and every chunk is padded to one size.

Shapes for ``T`` trials: gains (T, G) raw, metrics (T, M) raw, reward (T,), predicted /
predicted_std / p_survive (T,), fallback / crashed / alive (T,) bool, weights (T, B) belief mean
before the trial (zeros (T, 0) for adapters without a belief).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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
    p_survive: jax.Array
    fallback: jax.Array
    launched: jax.Array  # () bool: the initial segment did not crash


def episode_keys(key, n_trials: int):
    """The keys of one episode: (init, initial segment, adapter keys (T+1, 2), segment keys (T, 2)).

    Adapter key ``t`` is split as ``adapt_gains`` splits its key: the first half observes the
    result of trial ``t - 1``, the second half proposes the gains of trial ``t``.  So a robot
    driven by ``propose_gains`` and then ``adapt_gains`` with these keys repeats an episode exactly.
    """
    k_init, k_seg0, k_adapter, k_loop = jax.random.split(key, 4)
    return k_init, k_seg0, jax.random.split(k_adapter, n_trials + 1), jax.random.split(k_loop, n_trials)


def run_episode(system: System, adapter, n_trials: int, params, task, key, param_schedule=None) -> Episode:
    """One robot's full online adaptation.  ``param_schedule`` (T, P) optionally changes the
    physical parameters per trial (e.g. a drifting friction); otherwise ``params`` (P,) is fixed."""
    k_init, k_seg0, k_adapt, k_seg = episode_keys(key, n_trials)
    state = system.init_state(params, task, k_init)
    nominal = jnp.asarray(system.nominal_gains, jnp.float32)
    first = system.run_initial(params, nominal, task, state, k_seg0)
    a_state = adapter.init(first.context, k_adapt[0])
    schedule = jnp.broadcast_to(params, (n_trials,) + params.shape) if param_schedule is None else param_schedule

    def trial(carry, inputs):
        sim, context, a_state, alive = carry
        k_here, k_next, k_s, theta = inputs
        g_unit, a_state, info = adapter.propose(a_state, context, jax.random.split(k_here)[1])
        gains = system.gains.denormalise(g_unit)
        seg = system.run_segment(theta, gains, task, sim, k_s)
        ok = alive & ~seg.crashed
        a_state = adapter.observe(a_state, g_unit, seg.metrics, ok, jax.random.split(k_next)[0])
        weights = jnp.zeros((0,)) if info.weights is None else info.weights
        out = (gains, seg.metrics, system.reward(seg.metrics), info.mean_reward, info.std_reward,
               alive & seg.crashed, alive, weights, info.p_survive, info.fallback)
        return (seg.state, seg.context, a_state, ok), out

    init = (first.state, first.context, a_state, ~first.crashed)
    _, outs = jax.lax.scan(trial, init, (k_adapt[:-1], k_adapt[1:], k_seg, schedule))
    return Episode(*outs, launched=~first.crashed)


_PROGRAMS: dict = {}  # (system, n_trials) -> jitted batched episode


def batched_episode(system: System, n_trials: int):
    """jitted fn(adapter, batch) -> Episode over the leading axis of ``batch`` (params, task, key[, schedule])."""
    if (system, n_trials) not in _PROGRAMS:
        def one(adapter, b):
            return run_episode(system, adapter, n_trials, b["params"], b["task"], b["key"], b.get("schedule"))

        _PROGRAMS[system, n_trials] = jax.jit(jax.vmap(one, in_axes=(None, 0)))
    return _PROGRAMS[system, n_trials]


def compile_count() -> int:
    """Programs compiled so far by :func:`evaluate` (over every system, trial count and adapter kind)."""
    return sum(f._cache_size() for f in _PROGRAMS.values())


def balanced_chunk(n: int, chunk: int) -> int:
    """Rows per call when ``n`` rows run in calls of at most ``chunk``: as few calls as that allows,
    all of one size (one compile) and as equal as possible, so that the last call is not mostly
    padding (360 runs in chunks of 256 would simulate 512)."""
    calls = -(-n // max(chunk, 1))
    return -(-n // calls)


def evaluate(system: System, adapter, params, tasks, seeds, n_trials: int, chunk: int = 256, progress: bool = True,
             desc: str = "eval", param_schedules=None) -> Episode:
    """Every (run, seed) pair of a test set in vmapped, device-sharded calls of one compiled program.

    params (R, P) and tasks (pytree with leading axis R) pair up into R runs; seeds (S,) ints.
    param_schedules (R, T, P) optional.  Returns an Episode of numpy arrays shaped (R, S, ...).
    """
    from tqdm.auto import tqdm

    params = np.asarray(params, np.float32)
    R, S = params.shape[0], len(seeds)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    rep = lambda x: np.repeat(np.asarray(x), S, axis=0)  # noqa: E731
    batch = dict(params=rep(params), task=jax.tree.map(rep, tasks), key=np.tile(np.asarray(keys), (R, 1)))
    if param_schedules is not None:
        batch["schedule"] = rep(param_schedules)
    n = R * S
    size = balanced_chunk(n, chunk)
    fn = batched_episode(system, n_trials)
    parts = []
    with tqdm(total=n, desc=desc, unit="run", disable=not progress) as bar:
        for start in range(0, n, size):
            part = jax.tree.map(lambda x: x[start: start + size], batch)
            parts.append(map_sharded(fn, part, size=size, shared=adapter))
            bar.update(len(part["params"]))
    out = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    return jax.tree.map(lambda x: x.reshape((R, S) + x.shape[1:]), out)
