"""Exact Gaussian-process regression on padded, masked data (static shapes, jit and vmap safe).

A data set is ``x (N, D)``, ``y (N,)`` and ``mask (N,)`` bool; rows with ``mask=False`` are
padding (not yet observed, crashed, or non-finite) and have *no* effect on anything computed
here: the Gram matrix ``K + noise I`` is replaced on those rows and columns by the identity, their
residual by 0 and their cross-covariance with test points by 0.  The Cholesky factor then has a
unit diagonal on padded rows, which adds nothing to the log-determinant or to the solves, so the
posterior and the marginal likelihood equal those of the unpadded data exactly.

Kernels: Matern-5/2 and squared-exponential (RBF), both with ARD lengthscales and an output
scale.  Hyperparameters for the constant-mean Matern GP (:class:`MaternGP`) are stored
unconstrained and mapped through softplus (the convention of GPyTorch, whose defaults this
follows); :func:`map_objective` is the negative log marginal likelihood plus Gamma log-priors,
divided by the number of valid points, and :func:`fit_map` minimises it by Adam for a fixed
number of steps.

On several CPU devices of one process the batched Cholesky factorisations and triangular solves here
run one matrix per LAPACK call (``occam_jax.cpu_linalg``): jaxlib 0.10's batched CPU kernels can
otherwise deadlock there.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import optax
from jax.scipy.special import gammaln

_LOG_2PI = 1.8378770664093453


# ---------------------------------------------------------------------------------------
# Kernels: x1 (N, D), x2 (K, D) -> (N, K)
def _scaled_sqdist(x1, x2, lengthscale):
    d = (x1[:, None, :] - x2[None, :, :]) / lengthscale
    return jnp.sum(d**2, -1)


def rbf(x1, x2, lengthscale, outputscale):
    """outputscale * exp(-|(x1 - x2) / lengthscale|^2 / 2)."""
    return outputscale * jnp.exp(-0.5 * _scaled_sqdist(x1, x2, lengthscale))


def rbf_matmul(x1, x2, lengthscale, outputscale):
    """:func:`rbf` through ``|a|^2 + |b|^2 - 2 a.b`` (a, b the inputs over the lengthscales): one matmul and
    no (N, K, D) intermediate, which XLA's CPU fusions evaluate (and differentiate) several times slower.
    Equal up to rounding."""
    a, b = x1 / lengthscale, x2 / lengthscale
    d2 = jnp.sum(a**2, -1)[:, None] + jnp.sum(b**2, -1)[None, :] - 2.0 * a @ b.T
    return outputscale * jnp.exp(-0.5 * jnp.maximum(d2, 0.0))


def matern52(x1, x2, lengthscale, outputscale):
    """outputscale * (1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r),  r = |(x1 - x2) / lengthscale|."""
    d2 = _scaled_sqdist(x1, x2, lengthscale)
    r = jnp.sqrt(d2 + 1e-12)  # the epsilon keeps the gradient finite at r = 0
    s5r = jnp.sqrt(5.0) * r
    return outputscale * (1.0 + s5r + 5.0 / 3.0 * d2) * jnp.exp(-s5r)


# ---------------------------------------------------------------------------------------
# Cholesky with a compact reverse-mode rule
@jax.custom_vjp
def cholesky(A):
    """Lower Cholesky factor of a symmetric positive-definite (N, N) matrix.

    Same value as ``jnp.linalg.cholesky``; its gradient is the closed form
    ``A_bar = sym(L^-T Phi(L^T L_bar) L^-1)`` (Phi: lower triangle, half diagonal; Murray 2016),
    two triangular solves instead of the generic rule's much larger graph (faster to compile).
    """
    return jnp.linalg.cholesky(A)


def _cholesky_fwd(A):
    L = jnp.linalg.cholesky(A)
    return L, L


def _cholesky_bwd(L, L_bar):
    P = jnp.tril(L.T @ L_bar)
    P = P - 0.5 * jnp.diag(jnp.diagonal(P))
    S = jsl.solve_triangular(L, jsl.solve_triangular(L, P, lower=True, trans=1).T, lower=True, trans=1).T
    return (0.5 * (S + S.T),)


cholesky.defvjp(_cholesky_fwd, _cholesky_bwd)


# ---------------------------------------------------------------------------------------
# Masked exact inference
class Posterior(NamedTuple):
    """Cholesky factor of the masked ``K + noise I`` (N, N) and ``alpha = (K + noise I)^-1 r`` (N,)."""

    chol: jax.Array
    alpha: jax.Array
    mask: jax.Array


def masked_gram(K, noise, mask):
    """``K + noise I`` on valid rows/columns, the identity on padded ones.  (N, N)."""
    both = mask[:, None] & mask[None, :]
    eye = jnp.eye(K.shape[0], dtype=K.dtype)
    return jnp.where(both, K, 0.0) + eye * jnp.where(mask, noise, 1.0)


def condition(K, residual, noise, mask) -> Posterior:
    """Exact GP posterior from the prior Gram ``K`` (N, N) of the training inputs and residuals
    ``y - m(x)`` (N,); padded rows (``mask=False``) are ignored."""
    L = cholesky(masked_gram(K, noise, mask))
    r = jnp.where(mask, residual, 0.0)
    alpha = jsl.solve_triangular(L.T, jsl.solve_triangular(L, r, lower=True), lower=False)
    return Posterior(L, alpha, mask)


def predict(post: Posterior, K_cross, k_diag):
    """Posterior mean residual (K,) and latent variance (K,) at test points.

    ``K_cross`` (N, K) = k(x_train, x_test), ``k_diag`` (K,) = k(x_test, x_test) diagonal.
    Add the prior mean to the first and the noise to the second for the predictive of y.
    """
    Kc = jnp.where(post.mask[:, None], K_cross, 0.0)
    mean = Kc.T @ post.alpha
    v = jsl.solve_triangular(post.chol, Kc, lower=True)
    var = k_diag - jnp.sum(v**2, 0)
    return mean, jnp.maximum(var, 1e-12)


class Whitened(NamedTuple):
    """The masked posterior as a whitening: ``white`` W (N, N) with ``W^T W = (K + noise I)^-1`` on the
    valid rows and columns (the inverse Cholesky factor, for data appended in slot order) and the
    identity on padded ones, ``w = W r`` (N,).  Built one point at a time by :func:`append` (O(N^2) each);
    a prediction is one matmul (:func:`whitened_predict`)."""

    white: jax.Array
    w: jax.Array
    mask: jax.Array


def whitened_empty(n: int) -> Whitened:
    """No data yet: N padded slots."""
    return Whitened(jnp.eye(n), jnp.zeros((n,)), jnp.zeros((n,), bool))


def append(post: Whitened, slot, k_new, k_self, residual, noise, ok) -> Whitened:
    """Add one point in the padded ``slot`` when ``ok`` (else ``post`` unchanged).

    ``k_new`` (N,) = k(x_train, x_new) (padded rows are ignored), ``k_self`` () = k(x_new, x_new),
    ``residual`` () = y_new - m(x_new).  The bordered inverse factor: with ``l = W k`` and
    ``d^2 = k_self + noise - |l|^2`` (clipped below at ``noise``, its exact lower bound), the new row of W
    is ``(e_slot - l^T W) / d`` and ``w_slot = (residual - l . w) / d``.
    """
    l = post.white @ jnp.where(post.mask, k_new, 0.0)
    d = jnp.sqrt(jnp.maximum(k_self + noise - l @ l, noise))
    e = jnp.zeros_like(post.w).at[slot].set(1.0)
    row = (e - l @ post.white) / d
    ok = ok & ~post.mask[slot]
    return Whitened(post.white.at[slot].set(jnp.where(ok, row, post.white[slot])),
                    post.w.at[slot].set(jnp.where(ok, (residual - l @ post.w) / d, post.w[slot])),
                    post.mask.at[slot].set(post.mask[slot] | ok))


def whitened_predict(post: Whitened, K_cross, k_diag):
    """As :func:`predict`: posterior mean residual (K,) and latent variance (K,) at test points."""
    v = post.white @ jnp.where(post.mask[:, None], K_cross, 0.0)
    return v.T @ post.w, jnp.maximum(k_diag - jnp.sum(v**2, 0), 1e-12)


def log_marginal(K, residual, noise, mask):
    """log N(y; m, K + noise I) over the valid points only.  ()."""
    post = condition(K, residual, noise, mask)
    r = jnp.where(mask, residual, 0.0)
    n = jnp.sum(mask)
    return -0.5 * r @ post.alpha - jnp.sum(jnp.log(jnp.diagonal(post.chol))) - 0.5 * n * _LOG_2PI


def gaussian_kl(mean_q, cov_q, mean_p, cov_p):
    """KL( N(mean_q, cov_q) || N(mean_p, cov_p) ) for (K,) means and (K, K) covariances.  ()."""
    Lq = cholesky(cov_q)
    Lp = cholesky(cov_p)
    k = mean_q.shape[0]
    A = jsl.solve_triangular(Lp, Lq, lower=True)  # Lp^-1 Lq: tr(Sp^-1 Sq) = |A|_F^2
    d = jsl.solve_triangular(Lp, mean_p - mean_q, lower=True)
    logdet = 2.0 * (jnp.sum(jnp.log(jnp.diagonal(Lp))) - jnp.sum(jnp.log(jnp.diagonal(Lq))))
    return 0.5 * (jnp.sum(A**2) + d @ d - k + logdet)


def gamma_logpdf(x, concentration, rate):
    """log Gamma(x; concentration, rate) (shape-rate parametrisation, as GPyTorch's GammaPrior)."""
    return concentration * jnp.log(rate) - gammaln(concentration) + (concentration - 1.0) * jnp.log(x) - rate * x


# ---------------------------------------------------------------------------------------
# Constant mean + Matern-5/2 ARD kernel + Gaussian likelihood, fitted by MAP
class MaternGP(NamedTuple):
    """Unconstrained hyperparameters; every positive one is ``softplus(raw)`` (noise adds a floor)."""

    constant: jax.Array  # ()
    raw_lengthscale: jax.Array  # (D,)
    raw_outputscale: jax.Array  # ()
    raw_noise: jax.Array  # ()

    @classmethod
    def init(cls, dim: int) -> "MaternGP":
        """GPyTorch's defaults: raw values 0 (lengthscale = outputscale = softplus(0) = 0.693)."""
        z = jnp.zeros((), jnp.float32)
        return cls(z, jnp.zeros((dim,), jnp.float32), z, z)

    def lengthscale(self):
        return jax.nn.softplus(self.raw_lengthscale)

    def outputscale(self):
        return jax.nn.softplus(self.raw_outputscale)

    def noise(self, floor: float = 1e-4):
        return jax.nn.softplus(self.raw_noise) + floor


class GammaPriors(NamedTuple):
    """(concentration, rate) of the lengthscale and outputscale priors (LK-GP: (3, 6) and (2, 0.15))."""

    lengthscale: tuple[float, float] = (3.0, 6.0)
    outputscale: tuple[float, float] = (2.0, 0.15)


def matern_posterior(hp: MaternGP, x, y, mask, noise_floor: float = 1e-4) -> Posterior:
    K = matern52(x, x, hp.lengthscale(), hp.outputscale())
    return condition(K, y - hp.constant, hp.noise(noise_floor), mask)


def matern_predict(hp: MaternGP, post: Posterior, x_train, x_test):
    """Latent posterior mean (K,) and variance (K,) of the constant-mean Matern GP."""
    Kc = matern52(x_train, x_test, hp.lengthscale(), hp.outputscale())
    diag = jnp.full((x_test.shape[0],), hp.outputscale())
    mean, var = predict(post, Kc, diag)
    return mean + hp.constant, var


def map_objective(hp: MaternGP, x, y, mask, priors: GammaPriors = GammaPriors(), noise_floor: float = 1e-4):
    """-(log p(y | x, hp) + log p(hp)) / n_valid  (GPyTorch's ExactMarginalLogLikelihood, negated)."""
    K = matern52(x, x, hp.lengthscale(), hp.outputscale())
    lml = log_marginal(K, y - hp.constant, hp.noise(noise_floor), mask)
    log_prior = jnp.sum(gamma_logpdf(hp.lengthscale(), *priors.lengthscale)) + gamma_logpdf(
        hp.outputscale(), *priors.outputscale)
    return -(lml + log_prior) / jnp.maximum(jnp.sum(mask), 1)


def fit_map(x, y, mask, n_steps: int, lr: float, priors: GammaPriors = GammaPriors(), init: MaternGP | None = None,
            noise_floor: float = 1e-4) -> MaternGP:
    """``n_steps`` Adam steps on :func:`map_objective` from ``init`` (default: GPyTorch's init)."""
    hp = MaternGP.init(x.shape[-1]) if init is None else init
    opt = optax.adam(lr)
    grad = jax.grad(map_objective)

    def step(carry, _):
        hp, s = carry
        g = grad(hp, x, y, mask, priors, noise_floor)
        g = jax.tree.map(lambda a: jnp.where(jnp.isfinite(a), a, 0.0), g)
        upd, s = opt.update(g, s, hp)
        return (optax.apply_updates(hp, upd), s), None

    (hp, _), _ = jax.lax.scan(step, (hp, opt.init(hp)), None, length=n_steps)
    return hp
