"""The public online API: ``adapt_gains`` = Kalman update of the weight belief, then gain search.

    model = occam_jax.load_model("results/branin/model")
    state = occam_jax.init_adapt_state(model, context)          # context before the first run
    gains, state, info = occam_jax.adapt_gains(model, state, obs, key)

``adapt_gains`` is jitted, and works under ``jax.vmap`` (batch ``state``, ``observation`` and
``key``; share ``model``) and inside ``jax.lax.scan``.  Called eagerly on concrete values it
validates its input and raises ``ValueError`` naming the problem; under tracing it cannot raise,
so a non-finite measurement skips the update (``info["updated"]`` is False) and never reaches
the belief.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.adapters import OccamAdapter, OccamState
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
    """Online settings: the search, the update switch and replay."""

    search: SearchConfig = SearchConfig()
    adapt: bool = True  # False = context-only: never update the weights
    n_replay: int = 0  # extra Kalman steps on random past observations per call
    replay_size: int = 32

    def adapter(self, model: OccamModel) -> OccamAdapter:
        return OccamAdapter(model, self.search, self.adapt, self.n_replay, self.replay_size if self.n_replay else 0)


def empty_context(model: OccamModel) -> Context:
    c = model.config
    return Context(jnp.zeros((c.history_length, c.history_dim)), jnp.zeros((c.task_dim,)))


def init_adapt_state(model: OccamModel, context: Context | None = None, config: AdaptConfig = AdaptConfig()
                     ) -> OccamState:
    """Belief = the learned prior; ``context`` is the one the first gains will be run in."""
    context = empty_context(model) if context is None else context
    _check_context(model, context)
    return config.adapter(model).init(context)


@functools.partial(jax.jit, static_argnames=("config",))
def _adapt(model: OccamModel, state: OccamState, observation: Observation, key, config: AdaptConfig):
    adapter = config.adapter(model)
    k_obs, k_search = jax.random.split(key)
    gains_unit = jnp.clip(model.scalers.gains_to_unit(observation.gains), 0.0, 1.0)
    y = model.scale_metrics(observation.metrics)
    ok = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(observation.gains))
    state = adapter.observe(state, gains_unit, y, ok, k_obs)
    new_unit, state, info = adapter.propose(state, observation.context, k_search)
    gains = model.scalers.gains_from_unit(new_unit)
    return gains, state, dict(
        updated=ok & config.adapt,
        predicted_reward=info.mean_reward,
        predicted_std=info.std_reward,
        score=info.score,
        beta=info.beta,
        gains_unit=new_unit,
    )


def adapt_gains(model: OccamModel, state: OccamState, observation: Observation, key,
                config: AdaptConfig = AdaptConfig()):
    """Learn from ``observation`` and choose the next gains.

    Returns ``(gains (G,), new_state, info)``; ``info`` holds the predicted reward, its std, the
    acquisition score, the uncertainty weight and ``updated`` (whether the belief moved).
    """
    _check_observation(model, observation)
    return _adapt(model, state, observation, key, config)


# ---------------------------------------------------------------------------------------
def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_context(model: OccamModel, context: Context) -> None:
    c = model.config
    if tuple(np.shape(context.history))[-2:] != (c.history_length, c.history_dim) and c.history_length * c.history_dim:
        raise ValueError(f"context.history: expected trailing shape ({c.history_length}, {c.history_dim}), "
                         f"got {np.shape(context.history)}")
    if np.shape(context.task)[-1:] != (c.task_dim,):
        raise ValueError(f"context.task: expected trailing size {c.task_dim}, got shape {np.shape(context.task)}")


def _check_observation(model: OccamModel, obs: Observation) -> None:
    c = model.config
    if np.shape(obs.gains)[-1:] != (c.gain_dim,):
        raise ValueError(f"observation.gains: the model expects {c.gain_dim} gains, got shape {np.shape(obs.gains)}")
    if np.shape(obs.metrics)[-1:] != (c.n_metrics,):
        raise ValueError(f"observation.metrics: the model expects {c.n_metrics} metrics, got shape "
                         f"{np.shape(obs.metrics)}")
    _check_context(model, obs.context)
    if _concrete(obs.metrics) and not np.all(np.isfinite(np.asarray(obs.metrics))):
        raise ValueError("observation.metrics contains NaN or inf; the measurement would poison the belief "
                         "(under jit such a measurement is skipped instead)")
    if _concrete(obs.gains):
        g = np.asarray(obs.gains)
        lo, hi = np.asarray(model.scalers.gain_low), np.asarray(model.scalers.gain_high)
        if not np.all(np.isfinite(g)):
            raise ValueError("observation.gains contains NaN or inf")
        tol = 1e-5 * (hi - lo)
        if np.any(g < lo - tol) or np.any(g > hi + tol):
            raise ValueError(f"observation.gains outside the gain bounds [{lo}, {hi}]: {g}")
