"""Uncertainty calibration after training: one variance scale on Sigma0, Q and R.

The truth: data drawn from the model's own linear-Gaussian process with every covariance k times the
model's (w0 ~ N(mu, k Sigma0), a random walk with k Q before each seen point, noise k R), for which the
maximum-likelihood scale is k; and the Kalman filter's invariance under a common scale."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occam_jax.filter import Belief, filter_sequence
from occam_jax.model import ModelConfig, fit_scalers, init_model
from occam_jax.train import TrainData, calibrate_uncertainty, scale_uncertainty, task_phi, whitened_error
from sims import get_system

N_TASKS, POINTS, N_SEEN = 300, 24, 8


def _model():
    system = get_system("branin")
    cfg = ModelConfig.for_system(system, hidden=(16, 16), n_bases=4)
    scalers = fit_scalers(system, jnp.ones((64, 1)), jnp.zeros((64, 0, 0)), jnp.zeros((64, 0)))
    model = init_model(cfg, scalers, jax.random.PRNGKey(3))
    rng = np.random.default_rng(1)
    B = cfg.n_bases
    return model.replace(prior_mean=jnp.asarray(rng.normal(size=B), jnp.float32),
                         prior_chol=jnp.asarray(np.tril(rng.normal(size=(B, B))) * 0.5 + np.eye(B), jnp.float32),
                         q_chol=0.05 * jnp.eye(B), r_chol=0.5 * jnp.eye(1))


def _draw(model, k: float, seed: int = 0) -> TrainData:
    """Tasks from the model's generative process with every covariance times k."""
    rng = np.random.default_rng(seed)
    B = model.config.n_bases
    gains = jnp.asarray(rng.uniform(0, 1, (N_TASKS, POINTS, 2)), jnp.float32)
    empty = jnp.zeros((N_TASKS, POINTS, 0), jnp.float32)
    phi = np.asarray(jax.vmap(lambda g, t, h: task_phi(model, g, t, h))(gains, empty, empty))  # (N, P, B, 1)
    S0, Q, R = (np.asarray(m(), np.float64) * k for m in (model.prior_cov, model.Q, model.R))
    y = np.zeros((N_TASKS, POINTS, 1))
    for n in range(N_TASKS):
        w = rng.multivariate_normal(np.asarray(model.prior_mean), S0)
        for p in range(POINTS):
            if p < N_SEEN:
                w = w + rng.multivariate_normal(np.zeros(B), Q)
            y[n, p] = phi[n, p].T @ w + rng.multivariate_normal(np.zeros(1), R)
    return TrainData(gains=gains, task=empty, history=empty, y=jnp.asarray(y, jnp.float32),
                     valid=jnp.ones((N_TASKS, POINTS), bool))


@pytest.mark.parametrize("k", [0.2, 1.0, 6.0])
def test_calibration_recovers_the_scale_of_the_generating_process(k):
    model = _model()
    data = _draw(model, k)
    # 300 tasks x 16 unseen points: the mean of chi-squared(1) / 1 has a relative SE of 2 %
    assert abs(float(whitened_error(model, data, N_SEEN)) / k - 1) < 0.08
    calibrated, factor = calibrate_uncertainty(model, data, N_SEEN)
    assert abs(factor / k - 1) < 0.08
    assert abs(float(whitened_error(calibrated, data, N_SEEN)) - 1) < 1e-3


def test_a_common_scale_keeps_the_posterior_mean_and_scales_the_covariance():
    model, c = _model(), 3.7
    scaled = scale_uncertainty(model, c)
    data = _draw(model, 1.0, seed=5)
    phi = task_phi(model, data.gains[0], data.task[0], data.history[0])
    seen = jnp.arange(POINTS) < N_SEEN
    posts = [filter_sequence(Belief(m.prior_mean, m.prior_cov()), phi, data.y[0], m.Q(), m.R(), seen)
             for m in (model, scaled)]
    np.testing.assert_allclose(posts[1].mean, posts[0].mean, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(posts[1].cov, c * posts[0].cov, rtol=2e-3, atol=1e-5)


def test_bad_calibration_input_is_named():
    model = _model()
    data = _draw(model, 1.0)
    with pytest.raises(ValueError, match="n_seen"):
        calibrate_uncertainty(model, data, POINTS)
    with pytest.raises(ValueError, match="positive"):
        calibrate_uncertainty(model, data.replace(valid=jnp.zeros_like(data.valid)), N_SEEN)
