"""The Kalman filter against closed-form truths."""
import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.filter import Belief, filter_sequence, masked_update, predict, update


def _problem(key, n=12, B=5, M=3):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    phis = jax.random.normal(k1, (n, B, M))
    w_true = jax.random.normal(k2, (B,))
    R = 0.3 * jnp.eye(M) + 0.05
    ys = jnp.einsum("nbm,b->nm", phis, w_true) + 0.1 * jax.random.normal(k3, (n, M))
    A = jax.random.normal(k4, (B, B))
    prior = Belief(0.5 * jnp.ones(B), 0.5 * A @ A.T / B + jnp.eye(B))
    return phis, ys, R, prior


def blr_posterior(prior: Belief, phis, ys, R):
    """Bayesian linear regression posterior (dense, float64 numpy)."""
    S0 = np.asarray(prior.cov, np.float64)
    m0 = np.asarray(prior.mean, np.float64)
    Ri = np.linalg.inv(np.asarray(R, np.float64))
    P = np.linalg.inv(S0)
    b = P @ m0
    for phi, y in zip(np.asarray(phis, np.float64), np.asarray(ys, np.float64)):
        P = P + phi @ Ri @ phi.T
        b = b + phi @ Ri @ y
    cov = np.linalg.inv(P)
    return cov @ b, cov


def test_filter_with_zero_process_noise_equals_bayesian_linear_regression():
    phis, ys, R, prior = _problem(jax.random.PRNGKey(0))
    post = filter_sequence(prior, phis, ys, jnp.zeros((5, 5)), R)
    mean, cov = blr_posterior(prior, phis, ys, R)
    np.testing.assert_allclose(post.mean, mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(post.cov, cov, rtol=1e-3, atol=1e-6)


def test_process_noise_inflates_covariance_before_the_update():
    phis, ys, R, prior = _problem(jax.random.PRNGKey(1), n=1)
    Q = 0.2 * jnp.eye(5)
    post = update(prior, phis[0], ys[0], Q, R)
    # equals the BLR update from the inflated prior N(m, S + Q)
    mean, cov = blr_posterior(Belief(prior.mean, prior.cov + Q), phis, ys, R)
    np.testing.assert_allclose(post.mean, mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(post.cov, cov, rtol=1e-3, atol=1e-6)


def test_predict_is_linear_gaussian_pushforward():
    _, _, _, prior = _problem(jax.random.PRNGKey(2))
    phi = jax.random.normal(jax.random.PRNGKey(3), (5, 3))
    samples = jax.random.multivariate_normal(jax.random.PRNGKey(4), prior.mean, prior.cov, (200_000,))
    ys = samples @ phi
    mean, cov = predict(prior, phi)
    np.testing.assert_allclose(mean, ys.mean(0), atol=0.03)
    np.testing.assert_allclose(cov, np.cov(np.asarray(ys).T), rtol=0.03, atol=0.03)


def test_thousand_float32_updates_stay_symmetric_positive_definite():
    B, M, n = 15, 4, 1000
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    phis = jax.random.normal(k1, (n, B, M)) * jnp.logspace(-2, 1, B)[None, :, None]  # ill-conditioned
    ys = jax.random.normal(k2, (n, M))
    prior = Belief(jnp.zeros(B), jnp.eye(B))
    post = jax.jit(filter_sequence)(prior, phis, ys, 1e-6 * jnp.eye(B), 1e-3 * jnp.eye(M))
    assert post.cov.dtype == jnp.float32
    assert np.all(np.isfinite(post.cov)) and np.all(np.isfinite(post.mean))
    np.testing.assert_array_equal(post.cov, post.cov.T)
    assert np.linalg.eigvalsh(np.asarray(post.cov, np.float64)).min() > 0


def test_masked_update_ignores_nan_measurement():
    phis, ys, R, prior = _problem(jax.random.PRNGKey(6), n=1)
    bad = ys[0].at[1].set(jnp.nan)
    out = masked_update(prior, phis[0], bad, jnp.zeros((5, 5)), R, jnp.all(jnp.isfinite(bad)))
    np.testing.assert_array_equal(out.mean, prior.mean)
    np.testing.assert_array_equal(out.cov, prior.cov)
