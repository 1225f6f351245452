"""F-PACOH: functional KL, meta-objective and posterior against closed forms; training vmaps over
seeds; the adapter runs under the evaluation loop and never learns from invalid observations."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from occam_jax.baselines import fpacoh
from occam_jax.baselines.fpacoh import FPACOHConfig, f_pacoh, functional_kl, make_fpacoh_train
from occam_jax.evaluate import evaluate
from occam_jax.model import Scalers
from occam_jax.search import SearchConfig
from occam_jax.train import TrainData
from sims import get_system
from toys import SCALERS, SYSTEM, Recorder

SEARCH = SearchConfig(n_samples=128, n_previous=4, beta0=1.0, beta_step=0.0)
SMALL = dict(mean_hidden=(16,), kernel_hidden=(16,), n_steps=60, task_batch=3, lr=1e-2)
observe = jax.jit(lambda adapter, *args: adapter.observe(*args))


@jax.jit
def prior_parts(model, x):
    """The networks' outputs and the kernel's numbers: mean (N,), features (N, F), lengthscale, scale, noise."""
    return (model.mean_fn(x), model.feature_fn(x), jax.nn.softplus(model.raw_lengthscale),
            jax.nn.softplus(model.raw_outputscale), model.noise())


def parts64(model, x):
    return [np.asarray(a, np.float64) for a in prior_parts(model, jnp.asarray(x, jnp.float32))]


def np_se(a, b, ls, os_):
    return os_ * np.exp(-0.5 * (((a[:, None, :] - b[None, :, :]) / ls) ** 2).sum(-1))


def branin_data(system, n_tasks=24, n_points=16, seed=0):
    """Meta-training tasks drawn like the dataset (training-box theta, uniform gains), scaled."""
    k_t, k_g = jax.random.split(jax.random.PRNGKey(seed))
    theta = system.params.sample_train(k_t, (n_tasks,))
    gains = jax.random.uniform(k_g, (n_tasks, n_points, 2))
    f = jax.vmap(lambda g, p: system.evaluate(system.gains.denormalise(g), p))(gains, theta)[..., None]
    lo, hi = system.gains.arrays()
    scalers = Scalers(lo, hi, jnp.mean(f, (0, 1)), jnp.std(f, (0, 1)), jnp.zeros(0), jnp.zeros(0), jnp.zeros(()),
                      jnp.ones(()))
    valid = jnp.ones((n_tasks, n_points), bool).at[0, :3].set(False)
    data = TrainData(gains=gains, task=jnp.zeros((n_tasks, n_points, 0)), history=jnp.zeros((n_tasks, n_points, 0)),
                     y=jnp.where(valid[..., None], (f - scalers.metric_mean) / scalers.metric_std, 0.0), valid=valid)
    return data, scalers


@pytest.fixture(scope="module")
def trained():
    system = get_system("branin")
    data, scalers = branin_data(system)
    cfg = FPACOHConfig.for_system(system, **SMALL)
    train = make_fpacoh_train(cfg)
    models, losses = jax.vmap(train, in_axes=(0, None, None))(jax.random.split(jax.random.PRNGKey(0), 2), data,
                                                              scalers)
    return system, cfg, data, scalers, models, losses


def test_table4_values():
    b = FPACOHConfig.for_system(get_system("branin"))
    h = FPACOHConfig.for_system(get_system("hartmann"))
    assert (b.weight_decay, b.prior_factor, b.feature_dim, b.n_steps) == (3e-5, 0.06, 5, 2500)
    assert (h.weight_decay, h.prior_factor, h.feature_dim, h.n_steps) == (0.03, 0.23, 6, 2500)
    assert b.mean_hidden == b.kernel_hidden == (32, 32, 32)
    with pytest.raises(ValueError, match="context"):
        FPACOHConfig.for_system(SYSTEM)


def test_functional_kl_is_zero_at_the_hyper_prior_and_the_gaussian_kl_otherwise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(6, 2))
    K_hp = np_se(x, x, 0.2, 2.0) + 1e-3 * np.eye(6)
    kl = jax.jit(functional_kl, static_argnums=(3, 4, 5))
    zero = kl(jnp.zeros(6), jnp.asarray(K_hp, jnp.float32), jnp.asarray(x, jnp.float32), 0.2, 2.0, 1e-3)
    np.testing.assert_allclose(zero, 0.0, atol=1e-3)
    mq = rng.normal(size=6)
    A = rng.normal(size=(6, 6))
    Sq = 0.3 * A @ A.T + 0.1 * np.eye(6)
    Kpi = np.linalg.inv(K_hp)
    ref = 0.5 * (np.trace(Kpi @ Sq) + mq @ Kpi @ mq - 6 + np.linalg.slogdet(K_hp)[1] - np.linalg.slogdet(Sq)[1])
    got = kl(jnp.asarray(mq, jnp.float32), jnp.asarray(Sq, jnp.float32), jnp.asarray(x, jnp.float32), 0.2, 2.0, 1e-3)
    assert ref > 0
    np.testing.assert_allclose(got, ref, rtol=2e-3)


def test_task_loss_is_the_f_pacoh_objective(trained):
    system, cfg, data, scalers, models, _ = trained
    model = jax.tree.map(lambda a: a[0], models)
    x = model.standardise(data.gains[0])
    t = (data.y[0, :, 0] * -1.0 - model.t_mean) / model.t_std
    mask = data.valid[0]
    key = jax.random.PRNGKey(5)
    got = jax.jit(fpacoh.task_loss, static_argnums=5)(model, x, t, mask, key, 24)
    # by hand: exact MLL of the 13 valid points (scipy) and the Gaussian KL at the same measurement set
    x_kl = jax.jit(fpacoh._measurement_set, static_argnums=3)(key, x, mask, cfg, model.x_mean, model.x_std)
    xv, tv = np.asarray(x)[np.asarray(mask)], np.asarray(t)[np.asarray(mask)]
    m = len(xv)
    x_all = np.concatenate([xv, np.asarray(x_kl)])
    mean_all, f_all, ls, os_, noise = parts64(model, x_all)
    fv, fk, mv, mq = f_all[:m], f_all[m:], mean_all[:m], mean_all[m:]
    cov = np_se(fv, fv, ls, os_) + noise * np.eye(m)
    lml = stats.multivariate_normal(mv, cov).logpdf(tv)
    Sq = np_se(fk, fk, ls, os_) + cfg.kl_jitter * np.eye(cfg.n_kl)
    Sp = np_se(np.asarray(x_kl), np.asarray(x_kl), 0.2, 2.0) + 1e-3 * np.eye(cfg.n_kl)
    Spi = np.linalg.inv(Sp)
    kl = 0.5 * (np.trace(Spi @ Sq) + mq @ Spi @ mq - cfg.n_kl + np.linalg.slogdet(Sp)[1] - np.linalg.slogdet(Sq)[1])
    B, n = cfg.task_batch, 24
    mll = lml / m / (m if cfg.mll_divide_twice else 1)
    ref = -mll / B + cfg.prior_factor * (1 / math.sqrt(n) + 1 / (n * m)) * kl / B
    np.testing.assert_allclose(got, ref, rtol=2e-3)
    # the measurement set: half the task's valid inputs (distinct), half inside the gain box
    picked = np.asarray(x_kl[: cfg.n_kl // 2])
    assert len({tuple(r) for r in picked.round(6)}) == cfg.n_kl // 2
    assert all(np.any(np.all(np.isclose(xv, r, atol=1e-6), -1)) for r in picked)
    unit = np.asarray(x_kl[cfg.n_kl // 2:] * model.x_std + model.x_mean)
    assert np.all((unit >= -1e-5) & (unit <= 1 + 1e-5))


def test_training_vmaps_over_seeds_and_lowers_the_loss(trained):
    _, _, _, _, models, losses = trained
    assert losses.shape == (2, SMALL["n_steps"]) and np.all(np.isfinite(losses))
    first, last = np.asarray(losses[:, :10]).mean(1), np.asarray(losses[:, -10:]).mean(1)
    assert np.all(last < first)
    assert not np.allclose(models.raw_lengthscale[0], models.raw_lengthscale[1])  # seeds differ


def test_posterior_equals_the_dense_formulas_and_ignores_padding(trained):
    _, _, _, _, models, _ = trained
    model = jax.tree.map(lambda a: a[0], models)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(5, 2)).astype(np.float32)
    t = rng.normal(size=5).astype(np.float32)
    xs = rng.normal(size=(4, 2)).astype(np.float32)
    pred = jax.jit(lambda m, *a: m.posterior_predict(*a))
    mean, std = pred(model, jnp.asarray(x), jnp.asarray(t), jnp.ones(5, bool), jnp.asarray(xs))
    mean_all, f_all, ls, os_, noise = parts64(model, np.concatenate([x, xs]))
    f, fs, m, ms = f_all[:5], f_all[5:], mean_all[:5], mean_all[5:]
    K = np_se(f, f, ls, os_) + noise * np.eye(5)
    ks = np_se(f, fs, ls, os_)
    mean_n = ms + ks.T @ np.linalg.solve(K, t - m)
    var_n = os_ - np.einsum("ij,ij->j", ks, np.linalg.solve(K, ks)) + noise
    np.testing.assert_allclose(mean, mean_n * float(model.t_std) + float(model.t_mean), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(std, np.sqrt(var_n) * float(model.t_std), rtol=1e-3)
    # the same data among padded garbage rows
    xp = np.concatenate([rng.normal(0, 3, (3, 2)), x]).astype(np.float32)
    tp = np.concatenate([rng.normal(0, 30, 3), t]).astype(np.float32)
    got = pred(model, jnp.asarray(xp), jnp.asarray(tp), jnp.asarray([False] * 3 + [True] * 5), jnp.asarray(xs))
    np.testing.assert_allclose(got[0], mean, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got[1], std, rtol=1e-4)


def test_invalid_observations_never_enter(trained):
    system, _, _, _, models, _ = trained
    adapter = f_pacoh(jax.tree.map(lambda a: a[0], models), 6, SEARCH)
    state = adapter.init(system.empty_context(), None)
    k = jax.random.PRNGKey(0)
    state = observe(adapter, state, jnp.asarray([0.3, 0.4]), jnp.asarray([12.0]), jnp.asarray(True), k)
    assert int(state.n_obs) == 1
    for g, m, v in (([0.5, 0.5], [3.0], False), ([0.5, 0.5], [np.nan], True), ([0.5, 1.5], [3.0], True)):
        new = observe(adapter, state, jnp.asarray(g), jnp.asarray(m), jnp.asarray(v), k)
        assert int(new.trial) == int(state.trial) + 1
        for a, b in zip(jax.tree.leaves((new.feats, new.post, new.n_obs)), jax.tree.leaves((state.feats, state.post,
                                                                                              state.n_obs))):
            np.testing.assert_array_equal(a, b)


def test_the_online_posterior_is_the_dense_posterior_of_the_valid_observations(trained):
    system, _, _, _, models, _ = trained
    model = jax.tree.map(lambda a: a[0], models)
    adapter = f_pacoh(model, 5, SEARCH)
    state = adapter.init(system.empty_context(), None)
    k = jax.random.PRNGKey(0)
    offered = [([0.3, 0.4], 12.0, True), ([0.5, 0.5], 3.0, False), ([0.7, 0.2], 5.0, True), ([0.2, 0.2], np.nan, True),
               ([0.1, 0.9], 20.0, True), ([0.3, 0.41], 11.0, True), ([0.9, 0.6], 2.0, True)]
    for g, m, v in offered:
        state = observe(adapter, state, jnp.asarray(g), jnp.asarray([m]), jnp.asarray(v), k)
    assert int(state.n_obs) == 5
    # a full buffer keeps its first five valid observations
    full = observe(adapter, state, jnp.asarray([0.6, 0.6]), jnp.asarray([1.0]), jnp.asarray(True), k)
    for a, b in zip(jax.tree.leaves((full.feats, full.post)), jax.tree.leaves((state.feats, state.post))):
        np.testing.assert_array_equal(a, b)
    # the reference: the dense posterior (checked against the textbook formulas above) of the valid points,
    # with the standardised reward written out (Branin: one metric, cost weight -1)
    s = model.scalers
    kept = [(g, m) for g, m, v in offered if v and np.isfinite(m)]
    x = model.standardise(jnp.asarray([g for g, _ in kept]))
    t = (-(jnp.asarray([m for _, m in kept]) - s.metric_mean[0]) / s.metric_std[0] - model.t_mean) / model.t_std
    xs = model.standardise(jax.random.uniform(jax.random.PRNGKey(3), (64, 2)).at[0].set(jnp.asarray([0.3, 0.4])))
    got = jax.jit(lambda m, st, a: m.whitened_predict(st.feats, st.post, a))(model, state, xs)
    ref = jax.jit(lambda m, *a: m.posterior_predict(*a))(model, x, t, jnp.ones(5, bool), xs)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-4, atol=1e-4 * float(model.t_std))
    np.testing.assert_allclose(got[1], ref[1], rtol=1e-3)


def test_runs_under_jit_vmap_and_the_evaluation_loop_on_branin(trained):
    system, _, _, _, models, _ = trained
    adapter = f_pacoh(jax.tree.map(lambda a: a[0], models), 8, SEARCH)
    params = np.asarray(system.params.sample_ood(jax.random.PRNGKey(1), (3,), joint_side=True))
    ep = evaluate(system, Recorder(adapter), params, jnp.zeros((3, 0)), [0, 1], 8, progress=False)
    assert ep.metrics.shape == (3, 2, 8, 1) and np.all(np.isfinite(ep.metrics))
    np.testing.assert_array_equal(ep.weights.sum(-1), np.broadcast_to(np.arange(8), (3, 2, 8)))
    g = system.gains.sample(jax.random.PRNGKey(2), (4096,))
    uniform = jax.vmap(lambda p: system.evaluate(g, p))(jnp.asarray(params))
    assert ep.metrics[..., 0].min(-1).mean() < float(jnp.mean(uniform))


@pytest.mark.slow  # a second episode program (~20 s of compile); the Branin run above checks the masking too
def test_a_crash_ends_learning_in_the_evaluation_loop():
    # the toy system crashes in trial 2: only trials 0 and 1 are ever observed
    cfg = FPACOHConfig(gain_dim=1, cost_weights=SYSTEM.cost_weights, invert_metrics=SYSTEM.invert_metrics, **SMALL)
    toy = fpacoh._init_model(jax.random.PRNGKey(0), cfg, dict(x_mean=jnp.full(1, 0.5), x_std=jnp.full(1, 0.3),
                                                              t_mean=jnp.zeros(()), t_std=jnp.ones(())), SCALERS)
    ep = evaluate(SYSTEM, Recorder(f_pacoh(toy, 6, SEARCH)), np.full((1, 1), 0.5, np.float32), jnp.zeros((1, 0)),
                  [0], 6, progress=False)
    np.testing.assert_array_equal(ep.crashed[0, 0], [False, False, True, False, False, False])
    np.testing.assert_array_equal(ep.weights[0, 0].sum(-1), [0, 1, 2, 2, 2, 2])
