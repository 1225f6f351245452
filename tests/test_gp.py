"""Exact GP math against closed forms written out in numpy / scipy (float64 references)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from occam_jax.baselines import gp


def np_matern52(a, b, ls, os_):
    r = np.sqrt((((a[:, None, :] - b[None, :, :]) / ls) ** 2).sum(-1))
    return os_ * (1 + np.sqrt(5) * r + 5 * r**2 / 3) * np.exp(-np.sqrt(5) * r)


def np_rbf(a, b, ls, os_):
    return os_ * np.exp(-0.5 * (((a[:, None, :] - b[None, :, :]) / ls) ** 2).sum(-1))


# one compiled program per computation (eager op-by-op dispatch compiles every primitive)
posterior_at = jax.jit(lambda hp, x, y, mask, xs: gp.matern_predict(hp, gp.matern_posterior(hp, x, y, mask), x, xs))
objective_and_grad = jax.jit(jax.value_and_grad(gp.map_objective))
kl = jax.jit(gp.gaussian_kl)


@pytest.fixture
def problem():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (7, 2))
    y = np.sin(3 * x[:, 0]) + x[:, 1] ** 2
    xs = rng.uniform(-1, 1, (5, 2))
    hp = gp.MaternGP(constant=jnp.asarray(0.3), raw_lengthscale=jnp.asarray([0.2, -0.4]),
                     raw_outputscale=jnp.asarray(0.5), raw_noise=jnp.asarray(-2.0))
    return x, y, xs, hp


def dense_posterior(x, y, xs, ls, os_, noise, c):
    """The textbook formulas: m* = c + k*^T (K + s I)^-1 (y - c),  v* = k** - k*^T (K + s I)^-1 k*."""
    K = np_matern52(x, x, ls, os_) + noise * np.eye(len(x))
    ks = np_matern52(x, xs, ls, os_)
    mean = c + ks.T @ np.linalg.solve(K, y - c)
    var = os_ - np.einsum("ij,ij->j", ks, np.linalg.solve(K, ks))
    return mean, var


def test_kernels_match_their_formulas(problem):
    x, _, xs, _ = problem
    ls, os_ = np.array([0.7, 1.3]), 1.7
    np.testing.assert_allclose(jax.jit(gp.matern52)(jnp.asarray(x), jnp.asarray(xs), ls, os_), np_matern52(x, xs, ls, os_),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jax.jit(gp.rbf)(jnp.asarray(x), jnp.asarray(xs), ls, os_), np_rbf(x, xs, ls, os_),
                               rtol=1e-5, atol=1e-6)
    # Matern-5/2 at distance 0 is the output scale, and it is a valid covariance (PSD)
    K = np_matern52(x, x, ls, os_)
    np.testing.assert_allclose(np.diag(np.asarray(jax.jit(gp.matern52)(jnp.asarray(x), jnp.asarray(x), ls, os_))), os_,
                               rtol=1e-5)
    assert np.linalg.eigvalsh(K).min() > -1e-10


def test_posterior_equals_dense_closed_form(problem):
    x, y, xs, hp = problem
    ls, os_, noise = (np.asarray(v, np.float64) for v in (hp.lengthscale(), hp.outputscale(), hp.noise()))
    mean_ref, var_ref = dense_posterior(x, y, xs, ls, os_, noise, float(hp.constant))
    mean, var = posterior_at(hp, jnp.asarray(x), jnp.asarray(y), jnp.ones(7, bool), jnp.asarray(xs))
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(var, var_ref, rtol=1e-3, atol=1e-5)


def test_log_marginal_equals_scipy_gaussian_density(problem):
    x, y, _, hp = problem
    ls, os_, noise = (np.asarray(v, np.float64) for v in (hp.lengthscale(), hp.outputscale(), hp.noise()))
    cov = np_matern52(x, x, ls, os_) + noise * np.eye(7)
    ref = stats.multivariate_normal(np.full(7, float(hp.constant)), cov).logpdf(y)
    K = jax.jit(gp.matern52)(jnp.asarray(x), jnp.asarray(x), hp.lengthscale(), hp.outputscale())
    got = jax.jit(gp.log_marginal)(K, jnp.asarray(y) - hp.constant, hp.noise(), jnp.ones(7, bool))
    np.testing.assert_allclose(got, ref, rtol=1e-4)


def _padded(x, y, n_pad, seed=1):
    """The data interleaved with finite garbage rows at random positions, and its mask."""
    rng = np.random.default_rng(seed)
    n = len(x) + n_pad
    pos = np.sort(rng.choice(n, len(x), replace=False))
    xp = rng.normal(0, 5, (n, x.shape[1]))
    yp = rng.normal(0, 50, n)
    xp[pos], yp[pos] = x, y
    mask = np.zeros(n, bool)
    mask[pos] = True
    return jnp.asarray(xp), jnp.asarray(yp), jnp.asarray(mask)


def test_padded_masked_data_give_the_unpadded_posterior(problem):
    x, y, xs, hp = problem
    xp, yp, mask = _padded(x, y, 5)
    full = (jnp.asarray(x), jnp.asarray(y), jnp.ones(7, bool))
    ref = posterior_at(hp, *full, jnp.asarray(xs))
    got = posterior_at(hp, xp, yp, mask, jnp.asarray(xs))
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # the MAP objective and its gradient too
    (v_pad, g_pad), (v_full, g_full) = objective_and_grad(hp, xp, yp, mask), objective_and_grad(hp, *full)
    np.testing.assert_allclose(v_pad, v_full, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g_pad), jax.tree.leaves(g_full)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_empty_data_give_the_prior():
    hp = gp.MaternGP.init(2)
    x = jnp.ones((7, 2))
    mean, var = posterior_at(hp, x, jnp.full(7, 9.0), jnp.zeros(7, bool), jnp.zeros((5, 2)))
    np.testing.assert_allclose(mean, 0.0, atol=1e-7)
    np.testing.assert_allclose(var, np.log(2.0), rtol=1e-6)  # softplus(0)


def test_gaussian_kl_closed_form():
    rng = np.random.default_rng(2)
    A, B = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    Sq, Sp = A @ A.T + 0.5 * np.eye(4), B @ B.T + 0.5 * np.eye(4)
    mq, mp = rng.normal(size=4), rng.normal(size=4)
    # zero for identical Gaussians
    np.testing.assert_allclose(kl(jnp.asarray(mq), jnp.asarray(Sq), jnp.asarray(mq), jnp.asarray(Sq)),
                               0.0, atol=1e-5)
    # the multivariate closed form
    Spi = np.linalg.inv(Sp)
    ref = 0.5 * (np.trace(Spi @ Sq) + (mp - mq) @ Spi @ (mp - mq) - 4 + np.log(np.linalg.det(Sp) / np.linalg.det(Sq)))
    got = kl(jnp.asarray(mq), jnp.asarray(Sq), jnp.asarray(mp), jnp.asarray(Sp))
    np.testing.assert_allclose(got, ref, rtol=1e-4)
    assert got > 0
    # the univariate textbook form: log(s2/s1) + (s1^2 + (m1 - m2)^2) / (2 s2^2) - 1/2
    m1, s1, m2, s2 = 0.3, 0.7, -0.4, 1.9
    uni = np.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5
    got = kl(jnp.asarray([m1]), jnp.asarray([[s1**2]]), jnp.asarray([m2]), jnp.asarray([[s2**2]]))
    np.testing.assert_allclose(got, uni, rtol=1e-5)


def test_cholesky_gradient_equals_the_generic_rule():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    A = jnp.asarray(A @ A.T + 6 * np.eye(6), jnp.float32)
    W = jnp.asarray(rng.normal(size=(6, 6)), jnp.float32)
    mine = jax.jit(jax.grad(lambda a: jnp.sum(W * jnp.sin(gp.cholesky(a)))))(A)
    ref = jax.jit(jax.grad(lambda a: jnp.sum(W * jnp.sin(jnp.linalg.cholesky(a)))))(A)
    np.testing.assert_allclose(gp.cholesky(A), np.linalg.cholesky(np.asarray(A, np.float64)), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mine, ref, rtol=1e-4, atol=1e-6)


def test_gamma_log_density_matches_scipy():
    x = np.array([0.1, 0.5, 2.0, 7.0])
    for a, rate in ((3.0, 6.0), (2.0, 0.15)):
        np.testing.assert_allclose(jax.jit(gp.gamma_logpdf, static_argnums=(1, 2))(jnp.asarray(x), a, rate), stats.gamma(a, scale=1 / rate).logpdf(x),
                                   rtol=1e-5)


def test_map_fit_has_finite_gradients_and_lowers_the_objective(problem):
    x, y, _, _ = problem
    xp, yp, mask = _padded(x, y, 5)
    hp0 = gp.MaternGP.init(2)
    v0, g0 = objective_and_grad(hp0, xp, yp, mask)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(g0))
    hp = jax.jit(gp.fit_map, static_argnums=(3, 4))(xp, yp, mask, 200, 0.05)
    v, g = objective_and_grad(hp, xp, yp, mask)
    assert v < v0 - 0.1
    norm = lambda t: np.sqrt(sum(float(jnp.sum(a**2)) for a in jax.tree.leaves(t)))  # noqa: E731
    assert norm(g) < 0.5 * norm(g0)  # near a stationary point of the MAP objective


def test_rbf_matmul_is_the_rbf_kernel():
    rng = np.random.default_rng(4)
    a, b = rng.normal(0, 2, (9, 3)), rng.normal(0, 2, (6, 3))
    b[0] = a[2]  # distance 0: the output scale
    ls, os_ = np.array([0.7, 1.3, 2.1]), 1.7
    got = jax.jit(gp.rbf_matmul)(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), ls, os_)
    np.testing.assert_allclose(got, np_rbf(a, b, ls, os_), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got[2, 0], os_, rtol=1e-6)


@jax.jit
def grow(white_n, slots, k_rows, y, ok, noise, os_):
    """Append the points one by one: slot i gets point i with k_rows[i] = k(all points, point i)."""
    def step(post, inp):
        slot, k_new, r, o = inp
        return gp.append(post, slot, k_new, os_, r, noise, o), None
    post, _ = jax.lax.scan(step, white_n, (slots, k_rows, y, ok))
    return post


def test_appended_posterior_equals_the_dense_closed_form():
    # 40 points in 50 slots, in slot order; 6 of the offered observations are rejected (ok=False)
    rng = np.random.default_rng(5)
    n, N, F = 46, 50, 3
    x = rng.uniform(-2, 2, (n, F))
    x[7] = x[3] + 1e-3  # a near-duplicate: the ill-conditioned case
    y = np.sin(x).sum(-1) + 0.1 * rng.normal(size=n)
    ok = np.ones(n, bool)
    ok[[0, 5, 6, 20, 33, 45]] = False
    slots = np.cumsum(ok) - ok  # the adapter's rule: the next free slot
    ls, os_, noise = np.array([0.8, 1.1, 0.6]), 1.4, 1e-3
    # row i: k(x_j, x_i) for the point held in each slot j so far (garbage in slots not yet filled)
    held = np.full((N, F), 9.0)
    k_rows = np.zeros((n, N))
    for i in range(n):
        k_rows[i] = np_rbf(held, x[i:i + 1], ls, os_)[:, 0]
        k_rows[i, slots[i]:] = rng.normal(0, 9, N - slots[i])  # padding: never read
        if ok[i]:
            held[slots[i]] = x[i]
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    post = grow(gp.whitened_empty(N), jnp.asarray(slots), f32(k_rows), f32(y), jnp.asarray(ok), noise, os_)
    m = int(ok.sum())
    np.testing.assert_array_equal(post.mask, np.arange(N) < m)
    xv, yv = x[ok], y[ok]
    K = np_rbf(xv, xv, ls, os_) + noise * np.eye(m)
    # W^T W is the inverse on the valid block
    W = np.asarray(post.white, np.float64)[:m, :m]
    np.testing.assert_allclose(W.T @ W @ K, np.eye(m), atol=2e-4)
    # predictions: the textbook formulas (float64) and the dense Cholesky path
    xs = rng.uniform(-2, 2, (30, F))
    xs[0] = xv[4]
    ks = np.zeros((N, 30))
    ks[:m] = np_rbf(xv, xs, ls, os_)
    ks[m:] = rng.normal(0, 9, (N - m, 30))  # padded rows: ignored
    mean, var = jax.jit(gp.whitened_predict)(post, f32(ks), jnp.full(30, os_, jnp.float32))
    mean_ref = ks[:m].T @ np.linalg.solve(K, yv)
    var_ref = os_ - np.einsum("ij,ij->j", ks[:m], np.linalg.solve(K, ks[:m]))
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-4, atol=2e-4)
    np.testing.assert_allclose(var, var_ref, rtol=2e-3, atol=1e-5)
    Kp = np.zeros((N, N))
    Kp[:m, :m] = K - noise * np.eye(m)
    dense = jax.jit(lambda *a: gp.predict(gp.condition(*a[:4]), *a[4:]))(
        f32(Kp), f32(np.r_[yv, np.zeros(N - m)]), noise, post.mask, f32(ks), jnp.full(30, os_, jnp.float32))
    np.testing.assert_allclose(mean, dense[0], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(var, dense[1], rtol=2e-3, atol=1e-5)


def test_append_leaves_a_filled_slot_and_a_rejected_point_alone():
    post = grow(gp.whitened_empty(4), jnp.asarray([0, 1]), jnp.asarray([[0.0, 0, 0, 0], [0.5, 0, 0, 0]]),
                jnp.asarray([1.0, 2.0]), jnp.asarray([True, True]), 0.1, 1.0)
    for slot, ok in ((1, True), (2, False)):  # slot 1 is taken; ok=False
        again = jax.jit(gp.append)(post, slot, jnp.asarray([0.3, 0.2, 0.0, 0.0]), 1.0, 5.0, 0.1, ok)
        for a, b in zip(again, post):
            np.testing.assert_array_equal(a, b)
