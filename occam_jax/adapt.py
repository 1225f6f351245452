"""The public online API: ``adapt_gains`` = Kalman update of the weight belief, then gain search.

    model = occam_jax.load_model("results/branin/model")
    state = occam_jax.init_adapt_state(model, context)          # context before the first run
    gains, state, info = occam_jax.adapt_gains(model, state, obs, key)

``adapt_gains`` is exactly one ``observe`` and one ``propose`` of the OCCAM adapter
(``occam_jax.adapters.occam``), the same two functions the evaluation loop runs.  It is jitted,
works under ``jax.vmap`` (batch ``state``, ``observation`` and ``key``; share ``model``) and
inside ``jax.lax.scan``; the beta schedule and survival settings of ``config.search`` are traced,
so changing them does not recompile.

Fleets.  ``SearchConfig(shared_candidates=True)`` lets every robot of one vmapped call search the
same uniform candidates (those of the batch's first key) besides its own previous optima; for a
model without task features or history the basis network then evaluates them once per call
instead of once per robot (1,024 Branin robots: about 4x faster on a 2-core CPU).

Safe mode (robots).  ``AdaptConfig(search=SearchConfig(min_survival=..., survival_kappa=...,
trust_radius=..., best_margin=..., improve_kappa=..., survival_drop=...))`` turns on the chance constraint
on the predicted survival probability, the safe set around gains that already ran without a crash (with
``best_margin``, only around the best measured of them), and the improvement and survival-drop
constraints against the best of those gains (``occam_jax.search``);
the robots' validated settings are the ``search`` of ``experiments/configs.py``, and
``search.paper()`` is the paper's method.
``info`` reports ``safe_mode``, the predicted survival of the chosen gains and whether the
fallback (the incumbent, or the safest known gains) was used.

Bad input.  Called eagerly on concrete values it raises ``ValueError`` naming the problem (wrong
shapes, a batch passed without ``vmap``, Python lists, NaN/inf metrics, gains, history or task,
gains outside the bounds).  Under tracing it cannot raise; instead such an observation skips the
update (``info["updated"]`` is False), never enters the memory of previous optima, and a
non-finite context is replaced by the last finite one (``info["context_ok"]`` is False), so the
proposed gains stay finite and inside the bounds.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.adapters import OccamAdapter, OccamState, gains_in_box, occam
from occam_jax.model import OccamModel
from occam_jax.search import SearchConfig
from occam_jax.system import Context


class Observation(NamedTuple):
    """What the robot reports after running a set of gains for one interval.

    gains:   (G,) raw gains that were run;
    metrics: (M,) raw metrics measured with them (before inversion);
    context: the raw Context *now* (history window (H, D), task features (T,)); for the
             benchmarks both are empty arrays.
    """

    gains: jax.Array
    metrics: jax.Array
    context: Context


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    """Online settings: the search, the update switch, replay and the outlier gate."""

    search: SearchConfig = SearchConfig()
    adapt: bool = True  # False = context-only: never update the weights
    n_replay: int = 0  # extra Kalman steps on random past observations per call
    replay_size: int = 32
    innovation_gate: float = float("inf")  # skip measurements whose innovation distance exceeds it

    def adapter(self, model: OccamModel) -> OccamAdapter:
        return occam(model, self.search, adapt=self.adapt, n_replay=self.n_replay, replay_size=self.replay_size,
                     innovation_gate=self.innovation_gate)


def empty_context(model: OccamModel) -> Context:
    c = model.config
    return Context(jnp.zeros((c.history_length, c.history_dim)), jnp.zeros((c.task_dim,)))


def init_adapt_state(model: OccamModel, context: Context | None = None, config: AdaptConfig = AdaptConfig()
                     ) -> OccamState:
    """Belief = the learned prior; ``context`` is the one the first gains will be run in."""
    context = empty_context(model) if context is None else context
    _check_context(model, context, batched=False)
    return config.adapter(model).init(context)


@jax.jit
def _adapt(adapter: OccamAdapter, state: OccamState, observation: Observation, key):
    model = adapter.model
    k_obs, k_search = jax.random.split(key)
    gains_unit = model.scalers.gains_to_unit(observation.gains)
    ctx_ok = _finite(observation.context.history) & _finite(observation.context.task)
    ok = _finite(observation.metrics) & gains_in_box(gains_unit)
    state = adapter.observe(state, gains_unit, observation.metrics, ok, k_obs)
    _, _, enc_ok = adapter.encode(state, observation.context)
    new_unit, state, info = adapter.propose(state, observation.context, k_search)
    return model.scalers.gains_from_unit(new_unit), state, dict(
        updated=ok & adapter.adapt,
        context_ok=ctx_ok & enc_ok,
        predicted_reward=info.mean_reward,
        predicted_std=info.std_reward,
        predicted_survival=info.p_survive,
        fallback=info.fallback,
        safe_mode=adapter.hyper.safe_mode,
        score=info.score,
        beta=info.beta,
        gains_unit=new_unit,
    )


@jax.jit
def _propose(adapter: OccamAdapter, state: OccamState, context: Context, key):
    new_unit, state, info = adapter.propose(state, context, jax.random.split(key)[1])
    return adapter.model.scalers.gains_from_unit(new_unit), state, info


def propose_gains(model: OccamModel, state: OccamState, context: Context, key, config: AdaptConfig = AdaptConfig()):
    """The first gains, before anything was observed: one ``propose`` of the OCCAM adapter.

    Returns ``(gains (G,), new_state, AdaptInfo)``.  Later calls use :func:`adapt_gains`.
    """
    _check_context(model, context, batched=False)
    return _propose(config.adapter(model), state, context, key)


def adapt_gains(model: OccamModel, state: OccamState, observation: Observation, key,
                config: AdaptConfig = AdaptConfig()):
    """Learn from ``observation`` and choose the next gains.

    Returns ``(gains (G,), new_state, info)``; ``info`` holds the predicted reward, its std, the
    predicted survival probability, ``safe_mode``, whether the safe-mode fallback was used, the acquisition
    score, the uncertainty weight, ``updated`` (whether the belief moved) and ``context_ok``.
    """
    observation = _as_arrays(observation)
    _check_observation(model, observation)
    return _adapt(config.adapter(model), state, observation, key)


def _finite(x):
    return jnp.all(jnp.isfinite(x))


# ---------------------------------------------------------------------------------------
def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _as_arrays(obs: Observation) -> Observation:
    """Reject Python lists and tuples (they would fail deep inside JAX) with a message that says what to do."""
    for name, x in (("gains", obs.gains), ("metrics", obs.metrics), ("context.history", obs.context.history),
                    ("context.task", obs.context.task)):
        if isinstance(x, (list, tuple)):
            raise ValueError(f"observation.{name} is a Python {type(x).__name__}; pass an array "
                             f"(jnp.asarray({name.split('.')[-1]}, jnp.float32))")
    return obs


def _check_context(model: OccamModel, context: Context, batched: bool) -> None:
    c = model.config
    hist, task = np.shape(context.history), np.shape(context.task)
    want_h, want_t = (c.history_length, c.history_dim), (c.task_dim,)
    if hist[-2:] != want_h or task[-1:] != want_t:
        raise ValueError(f"context: expected history {want_h} and task {want_t} (empty arrays for a model without "
                         f"them), got {hist} and {task}")
    if not batched and (len(hist) > 2 or len(task) > 1):
        raise ValueError(f"context has leading batch axes (history {hist}, task {task}); adapt one robot per call "
                         "or wrap adapt_gains in jax.vmap over state, observation and key")
    for name, x in (("history", context.history), ("task", context.task)):
        if _concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            raise ValueError(f"context.{name} contains NaN or inf (under jit such a context is replaced by the last "
                             "finite one)")


def _check_observation(model: OccamModel, obs: Observation) -> None:
    c = model.config
    g_shape, m_shape = np.shape(obs.gains), np.shape(obs.metrics)
    if g_shape[-1:] != (c.gain_dim,):
        raise ValueError(f"observation.gains: the model expects {c.gain_dim} gains, got shape {g_shape}")
    if m_shape[-1:] != (c.n_metrics,):
        raise ValueError(f"observation.metrics: the model expects {c.n_metrics} metrics, got shape {m_shape}")
    if len(g_shape) > 1 or len(m_shape) > 1:
        raise ValueError(f"observation holds a batch (gains {g_shape}, metrics {m_shape}); adapt_gains takes one "
                         "robot: wrap it in jax.vmap over state, observation and key (see the README)")
    _check_context(model, obs.context, batched=False)
    if _concrete(obs.metrics) and not np.all(np.isfinite(np.asarray(obs.metrics))):
        raise ValueError("observation.metrics contains NaN or inf; the measurement would poison the belief "
                         "(under jit such a measurement is skipped instead)")
    if _concrete(obs.gains):
        g = np.asarray(obs.gains)
        lo, hi = np.asarray(model.scalers.gain_low), np.asarray(model.scalers.gain_high)
        if not np.all(np.isfinite(g)):
            raise ValueError("observation.gains contains NaN or inf (under jit such an observation is skipped)")
        tol = 1e-5 * (hi - lo)
        if np.any(g < lo - tol) or np.any(g > hi + tol):
            raise ValueError(f"observation.gains outside the gain bounds [{lo}, {hi}]: {g} (under jit such an "
                             "observation is skipped)")
