"""Random-walk Kalman filter on the basis weights w (the model's last linear layer).

Measurement model  y = Phi^T w + v,  v ~ N(0, R);  process model  w' = w + q,  q ~ N(0, Q).
``B`` = number of bases, ``M`` = number of metrics.  All solves use Cholesky factors; the
covariance update is the Joseph form, symmetrised, so it stays positive definite in float32.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl


class Belief(NamedTuple):
    """Gaussian belief over the basis weights: mean (B,), cov (B, B)."""

    mean: jax.Array
    cov: jax.Array


def symmetrise(a):
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def psd_solve(a, b, jitter: float = 1e-6):
    """Solve a x = b for symmetric positive definite a (n, n) and b (n, k) via Cholesky."""
    n = a.shape[-1]
    chol = jnp.linalg.cholesky(symmetrise(a) + jitter * jnp.eye(n, dtype=a.dtype))
    return jsl.cho_solve((chol, True), b)


def predict(belief: Belief, phi):
    """Predictive metric distribution without measurement noise.

    phi: (B, M).  Returns mean (M,) = Phi^T w and cov (M, M) = Phi^T Sigma Phi.
    """
    mean = phi.T @ belief.mean
    cov = symmetrise(phi.T @ belief.cov @ phi)
    return mean, cov


def update(belief: Belief, phi, y, Q, R) -> Belief:
    """One random-walk Kalman step with measurement y (M,), features phi (B, M)."""
    cov_prior = belief.cov + Q
    innovation = y - phi.T @ belief.mean
    S = symmetrise(phi.T @ cov_prior @ phi + R)  # (M, M)
    # K = Sigma^- Phi S^-1  computed as (S^-1 Phi^T Sigma^-)^T
    gain = psd_solve(S, phi.T @ cov_prior).T  # (B, M)
    mean = belief.mean + gain @ innovation
    I_KH = jnp.eye(phi.shape[0], dtype=phi.dtype) - gain @ phi.T
    cov = I_KH @ cov_prior @ I_KH.T + gain @ R @ gain.T
    return Belief(mean, symmetrise(cov))


def innovation_distance(belief: Belief, phi, y, Q, R):
    """() squared Mahalanobis distance of the innovation y - Phi^T w under S = Phi^T (Sigma + Q) Phi + R.

    Under the model it is chi-squared with M degrees of freedom: a gate on it rejects outliers.
    """
    innovation = y - phi.T @ belief.mean
    S = symmetrise(phi.T @ (belief.cov + Q) @ phi + R)
    return innovation @ psd_solve(S, innovation[:, None])[:, 0]


def masked_update(belief: Belief, phi, y, Q, R, valid) -> Belief:
    """``update`` where ``valid`` (bool scalar) is True, the belief unchanged otherwise.

    NaNs in y are replaced before the update so that they cannot leak through the
    ``where`` into gradients or the state.
    """
    y_safe = jnp.where(jnp.isfinite(y), y, 0.0)
    new = update(belief, phi, y_safe, Q, R)
    return jax.tree.map(lambda n, o: jnp.where(valid, n, o), new, belief)


def filter_sequence(belief: Belief, phis, ys, Q, R, mask=None) -> Belief:
    """Run ``update`` over a sequence: phis (N, B, M), ys (N, M), mask (N,) bool -> final Belief."""
    if mask is None:
        mask = jnp.ones(ys.shape[:1], bool)

    def step(b, inputs):
        phi, y, m = inputs
        return masked_update(b, phi, y, Q, R, m), None

    final, _ = jax.lax.scan(step, belief, (phis, ys, mask))
    return final
