"""The search objective: reward moments against the closed form, and the survival term."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occam_jax.filter import Belief
from occam_jax.model import ModelConfig, Scalers, init_model
from occam_jax.search import (SearchConfig, _score, candidates, check_survival, objective_weights, reward_moments, search,
                              select)

B, M, G = 4, 3, 2


def _model(survival_metric=2):
    cfg = ModelConfig(gain_dim=G, n_metrics=M, hidden=(8,), n_bases=B, cost_weights=(0.7, 0.3, 0.0),
                      invert_metrics=(True, True, False), survival_metric=survival_metric)
    scalers = Scalers(gain_low=jnp.zeros(G), gain_high=jnp.ones(G), metric_mean=jnp.array([0.5, 0.2, 0.6]),
                      metric_std=jnp.array([0.3, 0.1, 0.4]), history_min=jnp.zeros(0), history_max=jnp.zeros(0),
                      task_min=jnp.zeros(()), task_max=jnp.ones(()))
    return init_model(cfg, scalers, jax.random.PRNGKey(0))


def _belief(key):
    k1, k2 = jax.random.split(key)
    A = jax.random.normal(k2, (B, B))
    return Belief(jax.random.normal(k1, (B,)), A @ A.T + 0.1 * jnp.eye(B))


def test_reward_moments_match_the_closed_form():
    model, belief = _model(), _belief(jax.random.PRNGKey(1))
    g = jax.random.uniform(jax.random.PRNGKey(2), (16, G))
    task, latent = jnp.zeros(0), jnp.zeros(0)
    mean, std = reward_moments(model, belief, task, latent, g)
    phi = np.asarray(model.phi_unit(g, task, latent), np.float64)  # (N, B, M)
    r = np.asarray(model.config.cost_weights)
    for n in range(16):
        v = phi[n] @ r  # r . y = (Phi r) . w
        np.testing.assert_allclose(mean[n], v @ np.asarray(belief.mean), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(std[n], np.sqrt(v @ np.asarray(belief.cov) @ v), rtol=1e-4, atol=1e-5)


def test_survival_term_adds_the_predicted_survival_probability():
    """score(w_s) - score(0) = w_s * (P(survive) - its training mean), P in raw (0..1) units."""
    model, belief = _model(), _belief(jax.random.PRNGKey(3))
    g = jax.random.uniform(jax.random.PRNGKey(4), (32, G))
    task, latent = jnp.zeros(0), jnp.zeros(0)
    w_s = 2.5
    s0, mean0, *_ = _score(model, belief, task, latent, 0.0, g, SearchConfig().hyper())
    s1, mean1, *_ = _score(model, belief, task, latent, 0.0, g, SearchConfig(survival_weight=w_s).hyper())
    y_scaled = jnp.einsum("nbm,b->nm", model.phi_unit(g, task, latent), belief.mean)
    p_survive = model.scalers.unscale_metrics(y_scaled)[:, 2]
    np.testing.assert_allclose(s1 - s0, w_s * (p_survive - 0.6), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(mean1, mean0)  # the reported prediction stays the reward r . y
    np.testing.assert_allclose(objective_weights(model, w_s), [0.7, 0.3, w_s * 0.4], rtol=1e-6)


def test_a_large_survival_weight_picks_the_safest_candidate():
    model, belief = _model(), _belief(jax.random.PRNGKey(5))
    cfg = SearchConfig(n_samples=256, n_previous=1, n_jitter=0, survival_weight=1e4)
    prev, prev_ok = jnp.zeros((1, G)), jnp.zeros(1, bool)
    g, info = search(model, belief, jnp.zeros(0), jnp.zeros(0), prev, prev_ok, 0.0, jax.random.PRNGKey(6), cfg)
    pts, _ = candidates(jax.random.PRNGKey(6), G, prev, prev_ok, cfg)
    y = jnp.einsum("nbm,b->nm", model.phi_unit(pts, jnp.zeros(0), jnp.zeros(0)), belief.mean)
    np.testing.assert_allclose(g, pts[jnp.argmax(y[:, 2])])


def test_survival_weight_without_a_survival_metric_is_an_error():
    model = _model(survival_metric=None)
    with pytest.raises(ValueError, match="survival metric"):
        check_survival(model, SearchConfig(survival_weight=1.0))
    with pytest.raises(ValueError, match="survival metric"):
        check_survival(model, SearchConfig(min_survival=0.9))
