"""Uncertainty-aware gain search over the normalised gain box [0, 1]^G.

score(g) = r . mu(g) + beta * sqrt(r^T S(g) r),  with  mu = Phi(g)^T w,  S = Phi(g)^T Sigma Phi(g)
(r = the system's cost weights; beta > 0 explores, beta < 0 is risk-averse).  Candidates are
``n_samples`` uniform draws plus the previous optima and jittered copies of them (a fixed-size
ring buffer keeps shapes static).  Optionally the best ``refine_top_k`` candidates are refined by
projected gradient ascent on the same score through the differentiable model.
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

    @property
    def n_candidates(self) -> int:
        return self.n_samples + self.n_previous * (1 + self.n_jitter)


class SearchInfo(NamedTuple):
    score: jax.Array  # () acquisition value of the chosen gains
    mean_reward: jax.Array  # () predicted r . mu
    std_reward: jax.Array  # () predicted std of r . y
    beta: jax.Array  # () uncertainty weight used


def reward_moments(model: OccamModel, belief: Belief, task, latent, gains_unit):
    """Predicted reward mean and std for candidate gains (N, G) -> ((N,), (N,))."""
    phi = model.phi_unit(gains_unit, task, latent)  # (N, B, M)
    c = jnp.asarray(model.config.cost_weights, phi.dtype)
    v = phi @ c  # (N, B)
    mean = v @ belief.mean
    var = jnp.einsum("nb,bc,nc->n", v, belief.cov, v)
    return mean, jnp.sqrt(jnp.maximum(var, 0.0) + 1e-12)


def _score(model, belief, task, latent, beta, gains_unit):
    mean, std = reward_moments(model, belief, task, latent, gains_unit)
    return mean + beta * std, mean, std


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
        return jnp.sum(_score(model, belief, task, latent, beta, g)[0])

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
    score, mean, std = _score(model, belief, task, latent, beta, pts)
    score = jnp.where(valid, score, -jnp.inf)
    if cfg.refine_top_k > 0:
        _, top = jax.lax.top_k(score, cfg.refine_top_k)
        refined = refine(model, belief, task, latent, beta, pts[top], cfg)
        r_score, r_mean, r_std = _score(model, belief, task, latent, beta, refined)
        pts = jnp.concatenate([pts, refined])
        score, mean, std = (jnp.concatenate(p) for p in ((score, r_score), (mean, r_mean), (std, r_std)))
    best = jnp.argmax(score)
    return pts[best], SearchInfo(score[best], mean[best], std[best], jnp.asarray(beta, jnp.float32))
