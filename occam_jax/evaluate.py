"""Online evaluation: a whole test set runs as vmapped, device-sharded calls of compiled programs.

Episode: start the system, run one initial segment with the nominal gains (it produces the first
context; a crash there is a *launch failure*), then for each trial: propose gains, run them for
one segment reset-free, score the result, observe it.  A crash ends the run: later trials are
still simulated for static shapes but marked ``alive=False`` and never observed.

Every adapter runs through the same loop (``occam_jax.adapt_gains`` is the same observe/propose
pair, called one interval at a time).  The reported reward uses the system's fixed reporting
normaliser (:meth:`System.reward`), never a trained model's scalers, so the same gains on the same
test set score the same in every run.

Programs: the trials are a host loop over three jitted, vmapped programs: the adapter's
``propose`` and ``observe`` and the system's segment.  The physics (the initial segment and every
segment) is one program per system, shared by every adapter, so the same gains on the same robot
give the same bits whichever adapter chose them: a chaotic simulator (the quadruped) cannot turn
the rounding of two differently fused programs into a fall in one row and a walk in another.
The adapter is a traced pytree argument, so every seed's model and every traced search setting
re-use one pair of programs per adapter kind, and every chunk is padded to one size.

Shapes for ``T`` trials: gains (T, G) raw, metrics (T, M) raw, reward (T,), predicted /
predicted_std / p_survive (T,), fallback / crashed / alive (T,) bool, weights (T, B) belief mean
before the trial (zeros (T, 0) for adapters without a belief).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.sharding import map_sharded, replicate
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


_PHYSICS: dict = {}  # system -> (start, segment) jitted batched programs


def physics_programs(system: System):
    """The system's two jitted batched programs, shared by every adapter:
    ``start(b)`` (params, task, k_init, k_seg0) -> (state, context, crashed) after the initial segment
    with the nominal gains, and ``segment(b)`` (theta, g_unit, task, state, key) -> (gains raw, Segment,
    reward) of one trial."""
    if system in _PHYSICS:
        return _PHYSICS[system]
    nominal = jnp.asarray(system.nominal_gains, jnp.float32)

    def start(b):
        state = system.init_state(b["params"], b["task"], b["k_init"])
        first = system.run_initial(b["params"], nominal, b["task"], state, b["k_seg0"])
        return first.state, first.context, first.crashed

    def segment(b):
        gains = system.gains.denormalise(b["g_unit"])
        seg = system.run_segment(b["theta"], gains, b["task"], b["state"], b["key"])
        return gains, seg, system.reward(seg.metrics)

    _PHYSICS[system] = jax.jit(jax.vmap(start)), jax.jit(jax.vmap(segment))
    return _PHYSICS[system]


def _init(adapter, b):
    return adapter.init(b["context"], b["key"])


def _propose(adapter, b):
    g_unit, a_state, info = adapter.propose(b["a_state"], b["context"], jax.random.split(b["key"])[1])
    weights = jnp.zeros((0,)) if info.weights is None else info.weights
    return g_unit, a_state, (info.mean_reward, info.std_reward, weights, info.p_survive, info.fallback)


def _observe(adapter, b):
    return adapter.observe(b["a_state"], b["g_unit"], b["metrics"], b["ok"], jax.random.split(b["key"])[0])


# the adapter programs: the adapter is a traced argument, so jit caches one program per adapter kind
ADAPTER_PROGRAMS = tuple(jax.jit(jax.vmap(f, in_axes=(None, 0))) for f in (_init, _propose, _observe))


def run_chunk(system: System, adapter, n_trials: int, b, size: int) -> Episode:
    """One chunk of runs (leading axis n <= ``size``, padded to it): ``b`` holds params (n, P), task,
    key (n, 2) and optionally schedule (n, T, P).  Returns an Episode of numpy arrays (n, ...)."""
    start, segment = physics_programs(system)
    init, propose, observe = ADAPTER_PROGRAMS
    adapter = replicate(adapter)  # once per chunk, not at each of its 2 T + 1 adapter calls
    call = functools.partial(map_sharded, size=size)
    keys = jax.vmap(lambda k: episode_keys(k, n_trials))(jnp.asarray(b["key"]))
    k_init, k_seg0, k_adapt, k_seg = (np.asarray(k) for k in keys)
    sim, context, crashed = call(start, dict(params=b["params"], task=b["task"], k_init=k_init, k_seg0=k_seg0))
    a_state = call(init, dict(context=context, key=k_adapt[:, 0]), shared=adapter)
    launched = alive = ~crashed
    outs = []
    for t in range(n_trials):
        theta = b["params"] if "schedule" not in b else b["schedule"][:, t]
        g_unit, a_state, info = call(propose, dict(a_state=a_state, context=context, key=k_adapt[:, t]),
                                     shared=adapter)
        gains, seg, reward = call(segment, dict(theta=theta, g_unit=g_unit, task=b["task"], state=sim,
                                                key=k_seg[:, t]))
        ok = alive & ~seg.crashed
        a_state = call(observe, dict(a_state=a_state, g_unit=g_unit, metrics=seg.metrics, ok=ok,
                                     key=k_adapt[:, t + 1]), shared=adapter)
        mean, std, weights, p_survive, fallback = info
        outs.append((gains, seg.metrics, reward, mean, std, alive & seg.crashed, alive, weights, p_survive,
                     fallback))
        sim, context, alive = seg.state, seg.context, ok
    stacked = [np.stack(x, axis=1) for x in zip(*outs)]
    return Episode(*stacked, launched=launched)


def compile_count() -> int:
    """Programs compiled so far by :func:`evaluate` (over every system, trial count and adapter kind)."""
    physics = [f for pair in _PHYSICS.values() for f in pair]
    return sum(f._cache_size() for f in [*ADAPTER_PROGRAMS, *physics])


def balanced_chunk(n: int, chunk: int) -> int:
    """Rows per call when ``n`` rows run in calls of at most ``chunk``: as few calls as that allows,
    all of one size (one compile) and as equal as possible, so that the last call is not mostly
    padding (360 runs in chunks of 256 would simulate 512)."""
    calls = -(-n // max(chunk, 1))
    return -(-n // calls)


def evaluate(system: System, adapter, params, tasks, seeds, n_trials: int, chunk: int = 256, progress: bool = True,
             desc: str = "eval", param_schedules=None) -> Episode:
    """Every (run, seed) pair of a test set, in chunks of at most ``chunk`` runs (all padded to one
    size), each a host loop over trials of vmapped, device-sharded programs (:func:`run_chunk`).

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
    parts = []
    with tqdm(total=n, desc=desc, unit="run", disable=not progress) as bar:
        for start in range(0, n, size):
            part = jax.tree.map(lambda x: x[start: start + size], batch)
            parts.append(run_chunk(system, adapter, n_trials, part, size))
            bar.update(len(part["params"]))
    out = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    return jax.tree.map(lambda x: x.reshape((R, S) + x.shape[1:]), out)
