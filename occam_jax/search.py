"""Uncertainty-aware gain search over the normalised gain box [0, 1]^G.

score(g) = c . mu(g) + beta * sqrt(c^T S(g) c),  with  mu = Phi(g)^T w,  S = Phi(g)^T Sigma Phi(g)
and c = r + survival_weight * std_s * e_s  (r = the system's cost weights; beta > 0 explores,
beta < 0 is risk-averse).  The second term values the predicted probability of finishing the
interval without a crash (the system's ``survival_metric`` s, a 0/1 metric with standard
deviation std_s in the training data) at ``survival_weight`` reward units: a crash ends a run,
so it costs every later interval's reward, which the one-interval reward r . y cannot see.
Candidates are ``n_samples`` uniform draws plus the previous optima and jittered copies of them
(a fixed-size ring buffer keeps shapes static).  Optionally the best ``refine_top_k`` candidates
are refined by projected gradient ascent on the same score through the differentiable model.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from occam_jax.filter import Belief
from occam_jax.model import OccamModel


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    n_samples: int = 2048  # uniform candidates (the original's num_search_samples hint)
    n_previous: int = 32  # ring buffer of previous optima (>= the number of trials keeps all)
    n_jitter: int = 5  # jittered copies per previous optimum (car runner: 5 copies, sigma 0.03)
    jitter_std: float = 0.03
    beta0: float = 0.0  # uncertainty weight at trial 0
    beta_step: float = 0.0  # added per trial: beta_t = beta0 + t * beta_step
    refine_top_k: int = 0  # 0 = random search only
    refine_steps: int = 10
    refine_step_size: float = 0.05
    survival_weight: float = 0.0  # reward units per unit of survival probability (robots)

    @property
    def n_candidates(self) -> int:
        return self.n_samples + self.n_previous * (1 + self.n_jitter)


class SearchInfo(NamedTuple):
    score: jax.Array  # () acquisition value of the chosen gains
    mean_reward: jax.Array  # () predicted r . mu
    std_reward: jax.Array  # () predicted std of r . y
    beta: jax.Array  # () uncertainty weight used


def objective_weights(model: OccamModel, survival_weight: float):
    """(M,) weights c of the search objective c . y_scaled (see the module docstring)."""
    c = jnp.asarray(model.config.cost_weights, jnp.float32)
    if survival_weight == 0.0:
        return c
    k = model.config.survival_metric
    if k is None:
        raise ValueError("survival_weight > 0 needs a model of a system with a survival_metric")
    return c.at[k].add(survival_weight * model.scalers.metric_std[k])


def _moments(phi, belief: Belief, c):
    """Mean and std of c . y for Phi (N, B, M): ((N,), (N,))."""
    v = phi @ c.astype(phi.dtype)  # (N, B)
    mean = v @ belief.mean
    var = jnp.einsum("nb,bc,nc->n", v, belief.cov, v)
    return mean, jnp.sqrt(jnp.maximum(var, 0.0) + 1e-12)


def reward_moments(model: OccamModel, belief: Belief, task, latent, gains_unit):
    """Predicted reward r . y mean and std for candidate gains (N, G) -> ((N,), (N,))."""
    phi = model.phi_unit(gains_unit, task, latent)  # (N, B, M)
    return _moments(phi, belief, jnp.asarray(model.config.cost_weights))


def _score(model, belief, task, latent, beta, gains_unit, survival_weight: float = 0.0):
    """(score, reward mean, reward std), each (N,)."""
    phi = model.phi_unit(gains_unit, task, latent)
    mean, std = _moments(phi, belief, jnp.asarray(model.config.cost_weights))
    if survival_weight == 0.0:
        return mean + beta * std, mean, std
    o_mean, o_std = _moments(phi, belief, objective_weights(model, survival_weight))
    return o_mean + beta * o_std, mean, std


def candidates(key, gain_dim: int, previous, previous_valid, cfg: SearchConfig):
    """Uniform samples + previous optima + jittered copies: ((N, G), valid (N,))."""
    k_u, k_j = jax.random.split(key)
    uniform = jax.random.uniform(k_u, (cfg.n_samples, gain_dim))
    jitter = previous[:, None, :] + cfg.jitter_std * jax.random.normal(k_j, (cfg.n_previous, cfg.n_jitter, gain_dim))
    jitter = jnp.clip(jitter, 0.0, 1.0).reshape(-1, gain_dim)
    pts = jnp.concatenate([uniform, previous, jitter], 0)
    valid = jnp.concatenate(
        [jnp.ones(cfg.n_samples, bool), previous_valid, jnp.repeat(previous_valid, cfg.n_jitter)], 0
    )
    return pts, valid


def refine(model, belief, task, latent, beta, starts, cfg: SearchConfig):
    """Projected gradient ascent from ``starts`` (K, G); returns the refined points (K, G)."""

    def total(g):
        return jnp.sum(_score(model, belief, task, latent, beta, g, cfg.survival_weight)[0])

    grad = jax.grad(total)

    def step(g, i):
        d = grad(g)
        d = d / (jnp.linalg.norm(d, axis=-1, keepdims=True) + 1e-8)
        size = cfg.refine_step_size * (1.0 - i / cfg.refine_steps)
        return jnp.clip(g + size * d, 0.0, 1.0), None

    out, _ = jax.lax.scan(step, starts, jnp.arange(cfg.refine_steps, dtype=jnp.float32))
    return out


def search(model: OccamModel, belief: Belief, task, latent, previous, previous_valid, beta, key,
           cfg: SearchConfig):
    """Best normalised gains (G,) for one encoded context; returns (gains, SearchInfo)."""
    pts, valid = candidates(key, model.config.gain_dim, previous, previous_valid, cfg)
    score, mean, std = _score(model, belief, task, latent, beta, pts, cfg.survival_weight)
    score = jnp.where(valid, score, -jnp.inf)
    if cfg.refine_top_k > 0:
        _, top = jax.lax.top_k(score, cfg.refine_top_k)
        refined = refine(model, belief, task, latent, beta, pts[top], cfg)
        r_score, r_mean, r_std = _score(model, belief, task, latent, beta, refined, cfg.survival_weight)
        pts = jnp.concatenate([pts, refined])
        score, mean, std = (jnp.concatenate(p) for p in ((score, r_score), (mean, r_mean), (std, r_std)))
    best = jnp.argmax(score)
    return pts[best], SearchInfo(score[best], mean[best], std[best], jnp.asarray(beta, jnp.float32))
