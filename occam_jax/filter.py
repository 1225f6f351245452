"""Random-walk Kalman filter on the basis weights w (the model's last linear layer).

Measurement model  y = Phi^T w + v,  v ~ N(0, R);  process model  w' = w + q,  q ~ N(0, Q).
``B`` = number of bases, ``M`` = number of metrics.  Every update goes through the Cholesky
factor L of the innovation covariance S = Phi^T Sigma^- Phi + R: with W = L^-1 (Sigma^- Phi)^T,
the posterior covariance is Sigma^- - W^T W (a PSD matrix subtracted in O(B^2 M), no gain matrix
formed) and symmetrised.  ``filter_sequence`` recomputes each step in the backward pass instead
of storing its intermediates.

The matrices are tiny (B <= 15, M <= 5) and training vmaps the filter over tasks and seeds.
Small products are therefore written as broadcast multiply-and-sum and the M x M Cholesky whitening
is unrolled, so that XLA fuses them into loops over the batch instead of calling a matrix kernel
(or LAPACK) per task; larger products (every product at B = 15) stay dots.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

# largest M x M system whitened by the unrolled Cholesky; larger ones use LAPACK
UNROLL_MAX = 8
# largest product n k m written as a multiply-and-sum (n_bases 5: every product; 15: none, the fused
# products then cost more than the dots under a seed vmap)
FUSED_MAX = 128


class Belief(NamedTuple):
    """Gaussian belief over the basis weights: mean (B,), cov (B, B)."""

    mean: jax.Array
    cov: jax.Array


def symmetrise(a):
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def matmul(a, b):
    """a (..., n, k) @ b (..., k, m): a broadcast product and a sum when n k m is small (XLA fuses it
    with its neighbours under vmap), else a dot (the products would dominate)."""
    n, k = a.shape[-2:]
    if n * k * b.shape[-1] <= FUSED_MAX:
        return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)
    return a @ b


def _cholesky_unrolled(a):
    """Lower Cholesky factor of a small SPD matrix a (n, n), n static, as scalar loops."""
    n = a.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = a[..., j, j] - sum(L[j][k] ** 2 for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(d, jnp.finfo(a.dtype).tiny))
        for i in range(j + 1, n):
            L[i][j] = (a[..., i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    zero = jnp.zeros_like(a[..., 0, 0])
    return jnp.stack([jnp.stack([L[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)], -2)


def _forward_rows(L, b) -> list:
    """Rows of z = L^-1 b for L (n, n) lower, b (n, k): forward substitution, unrolled."""
    z = []
    for i in range(L.shape[-1]):
        z.append((b[..., i, :] - sum(L[..., i, k, None] * z[k] for k in range(i))) / L[..., i, i, None])
    return z


def _regularised(a, jitter: float):
    return symmetrise(a) + jitter * jnp.eye(a.shape[-1], dtype=a.dtype)


def whiten(a, b, jitter: float = 1e-6):
    """L^-1 b for the lower Cholesky factor L of symmetric positive definite a (n, n); b (n, k)."""
    a = _regularised(a, jitter)
    if a.shape[-1] <= UNROLL_MAX:
        return jnp.stack(_forward_rows(_cholesky_unrolled(a), b), -2)
    return jsl.solve_triangular(jnp.linalg.cholesky(a), b, lower=True)


def predict(belief: Belief, phi):
    """Predictive metric distribution without measurement noise.

    phi: (B, M).  Returns mean (M,) = Phi^T w and cov (M, M) = Phi^T Sigma Phi.
    """
    mean = jnp.sum(phi * belief.mean[:, None], 0)
    cov = symmetrise(matmul(phi.T, matmul(belief.cov, phi)))
    return mean, cov


def update(belief: Belief, phi, y, Q, R) -> Belief:
    """One random-walk Kalman step with measurement y (M,), features phi (B, M)."""
    cov_prior = belief.cov + Q
    innovation = y - jnp.sum(phi * belief.mean[:, None], 0)
    cov_phi = matmul(cov_prior, phi)  # (B, M)
    S = matmul(phi.T, cov_phi) + R  # (M, M)
    # with S = L L^T:  K = C S^-1 = W^T L^-1,  K S K^T = W^T W  for C = Sigma^- Phi,  W = L^-1 C^T
    white = whiten(S, jnp.concatenate([cov_phi.T, innovation[:, None]], -1))  # (M, B + 1)
    W, white_innovation = white[:, :-1], white[:, -1]
    mean = belief.mean + jnp.sum(W * white_innovation[:, None], 0)
    cov = cov_prior - matmul(W.T, W)
    return Belief(mean, symmetrise(cov))


def innovation_distance(belief: Belief, phi, y, Q, R):
    """() squared Mahalanobis distance of the innovation y - Phi^T w under S = Phi^T (Sigma + Q) Phi + R.

    Under the model it is chi-squared with M degrees of freedom: a gate on it rejects outliers.
    """
    innovation = y - jnp.sum(phi * belief.mean[:, None], 0)
    S = matmul(phi.T, matmul(belief.cov + Q, phi)) + R
    return jnp.sum(whiten(S, innovation[:, None]) ** 2)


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

    final, _ = jax.lax.scan(jax.checkpoint(step), belief, (phis, ys, mask))
    return final
