"""Reptile baseline: inner loop = Adam written out by hand, masking, the meta-update formula, and
an online run on Branin against random search (known optimum 0.397887 at the nominal parameters)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occam_jax.baselines.reptile import (ReptileConfig, ReptileModel, ReptileNet, adapt_params, init_params,
                                         inner_masks, make_meta_step, make_reptile_train, reptile,
                                         reptile_model_config)
from occam_jax.model import ModelConfig, Scalers
from occam_jax.search import SearchConfig, candidates
from occam_jax.system import Context
from occam_jax.train import TrainData

B1, B2, EPS = 0.9, 0.999, 1e-8  # optax.adam defaults


def tiny_config(**kw):
    base = dict(gain_dim=2, n_metrics=2, hidden=(5, 4), cost_weights=(-1.0, 0.5), invert_metrics=(False, True))
    return ModelConfig(**{**base, **kw})


def identity_scalers(G=2, M=2):
    return Scalers(gain_low=jnp.zeros(G), gain_high=jnp.ones(G), metric_mean=jnp.zeros(M), metric_std=jnp.ones(M),
                   history_min=jnp.zeros(0), history_max=jnp.zeros(0), task_min=jnp.zeros(()),
                   task_max=jnp.ones(()))


def hand_loss(net, params, x, y, task=None, hist=None):
    """Mean over points of the mean over metrics of the squared error (one context for all points)."""
    n = x.shape[0]
    task = jnp.zeros((n, 0)) if task is None else jnp.broadcast_to(task, (n,) + task.shape)
    hist = jnp.zeros((n, 0)) if hist is None else jnp.broadcast_to(hist, (n,) + hist.shape)
    pred = net.apply({"params": params}, x, task, hist)
    return jnp.mean(jnp.mean((pred - y) ** 2, axis=-1))


def hand_adam(params, grads_fn, lr, n_steps):
    """Adam from zero moments: m = b1 m + (1-b1) g, v = b2 v + (1-b2) g^2,
    p -= lr * (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps).  (One compiled call.)"""
    return jax.jit(lambda p: _hand_adam(p, grads_fn, lr, n_steps))(params)


def _hand_adam(params, grads_fn, lr, n_steps):
    def step(t, state):
        params, m, v = state
        g = grads_fn(params)
        m = jax.tree.map(lambda a, b: B1 * a + (1 - B1) * b, m, g)
        v = jax.tree.map(lambda a, b: B2 * a + (1 - B2) * b * b, v, g)
        t = (t + 1).astype(jnp.float32)
        params = jax.tree.map(lambda p, a, b: p - lr * (a / (1 - B1**t)) / (jnp.sqrt(b / (1 - B2**t)) + EPS),
                              params, m, v)
        return params, m, v

    zeros = jax.tree.map(jnp.zeros_like, params)
    return jax.lax.fori_loop(0, n_steps, step, (params, zeros, zeros))[0]


def close(a, b, atol=1e-6):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=1e-5)


@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_config()
    params = init_params(cfg, jax.random.PRNGKey(0))
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    x = jax.random.uniform(k1, (7, 2))
    y = jax.random.normal(k2, (7, 2))
    return cfg, ReptileNet(cfg), params, x, y


def test_zero_inner_steps_keep_the_meta_initialisation(tiny):
    cfg, net, params, x, y = tiny
    e = jnp.zeros((7, 0))
    out = jax.jit(lambda p: adapt_params(net, p, x, e, e, y, jnp.ones((0, 7), bool), 1e-2))(params)
    close(out, params, atol=0.0)
    # with zero inner steps the adapter proposes the meta-initialisation's best candidate after
    # observations; guaranteed candidates include a previously run gain (here the meta-init's best
    # point on a fine grid, run by a crashed trial), so the proposal scores at least as well
    apply = jax.jit(lambda g: net.apply({"params": params}, g, jnp.zeros(g.shape[:1] + (0,)),
                                        jnp.zeros(g.shape[:1] + (0,))) @ jnp.array([-1.0, 0.5]))
    grid = jnp.stack(jnp.meshgrid(jnp.linspace(0, 1, 41), jnp.linspace(0, 1, 41)), -1).reshape(-1, 2)
    r_grid = apply(grid)
    model = ReptileModel(params, identity_scalers(), cfg, ReptileConfig())
    ad = reptile(model, SearchConfig(n_samples=16, n_previous=4), n_trials=4, inner_steps=0, guaranteed=True)
    ctx = Context(jnp.zeros((0, 0)), jnp.zeros((0,)))
    observe = jax.jit(ad.observe)
    s = observe(ad.init(ctx), grid[jnp.argmax(r_grid)], jnp.ones(2), False, None)
    for i in range(3):
        s = observe(s, x[i], jnp.abs(y[i]), True, None)
    key = jax.random.PRNGKey(3)
    g, _, info = jax.jit(ad.propose)(s, ctx, key)
    cands, ok = candidates(key, 2, s.previous, s.previous_valid, ad.search)
    assert int(ok.sum()) == 16 + 4 * (1 + ad.search.n_jitter)
    reward = jnp.where(ok, apply(cands), -jnp.inf)
    np.testing.assert_allclose(float(info.mean_reward), float(reward.max()), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g), np.asarray(cands[jnp.argmax(reward)]))
    assert float(info.mean_reward) >= float(r_grid.max()) - 1e-6


def test_inner_steps_equal_hand_written_adam(tiny):
    cfg, net, params, x, y = tiny
    e = jnp.zeros((7, 0))
    grads = jax.grad(lambda p: hand_loss(net, p, x, y))
    out1, out2 = jax.jit(lambda p: [adapt_params(net, p, x, e, e, y, jnp.ones((n, 7), bool), 3e-3)
                                    for n in (1, 2)])(params)
    close(out1, hand_adam(params, grads, 3e-3, 1))
    close(out2, hand_adam(params, grads, 3e-3, 2))
    out = out2
    # and the step really moves the weights (not a no-op)
    assert max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(params))) > 1e-3


def test_masked_points_never_matter(tiny):
    cfg, net, params, x, y = tiny
    keep = jnp.array([True, False, True, True, False, True, False])
    xb = jnp.where(keep[:, None], x, jnp.nan)  # invalid rows hold NaNs
    yb = jnp.where(keep[:, None], y, 1e6)
    e = jnp.zeros((7, 0))
    xv, yv = x[np.asarray(keep)], y[np.asarray(keep)]
    ev = jnp.zeros((4, 0))
    padded, direct = jax.jit(lambda p: (adapt_params(net, p, xb, e, e, yb, jnp.broadcast_to(keep, (4, 7)), 1e-2),
                                        adapt_params(net, p, xv, ev, ev, yv, jnp.ones((4, 4), bool), 1e-2)))(params)
    close(padded, direct, atol=1e-5)
    close(direct, hand_adam(params, jax.grad(lambda p: hand_loss(net, p, xv, yv)), 1e-2, 4), atol=1e-5)


def test_adapter_buffer_skips_invalid_observations():
    """Crashed, NaN and out-of-box observations interleaved = the same adapted net as the valid ones
    alone; the buffer holds OCCAM's scaled targets and the proposal's scaled context (robot sizes)."""
    cfg = tiny_config(history_length=3, history_dim=2, task_dim=2, encoder_hidden=(4,), latent_dim=3)
    net = ReptileNet(cfg)
    params = init_params(cfg, jax.random.PRNGKey(7))
    sc = identity_scalers().replace(history_min=jnp.array([0.0, -1.0]), history_max=jnp.array([2.0, 1.0]),
                                    task_min=jnp.array(-2.0), task_max=jnp.array(2.0))
    model = ReptileModel(params, sc, cfg, ReptileConfig())
    ad = reptile(model, SearchConfig(n_samples=8), n_trials=10, inner_steps=5)
    ctx = Context(jnp.array([[1.0, 0.0], [2.0, 1.0], [0.0, -1.0]]), jnp.array([0.0, 4.0]))
    k1, k2 = jax.random.split(jax.random.PRNGKey(8))
    x, raw = jax.random.uniform(k1, (4, 2)), jnp.abs(jax.random.normal(k2, (4, 2))) + 0.1
    observe, adapted = jax.jit(ad.observe), jax.jit(ad.adapted_params)
    a = b = ad.init(ctx)
    bad = [(x[0], raw[0], False), (x[1], raw[1].at[0].set(jnp.nan), True), (jnp.array([1.5, 0.2]), raw[2], True)]
    for i in range(4):
        a = observe(a, x[i], raw[i], True, None)
        b = observe(b, *bad[i % 3], None)
        b = observe(b, x[i], raw[i], True, None)
    assert int(b.count) == 4 and int(b.trial) == 8
    assert np.all(np.asarray(b.valid) == (np.arange(10) < 4))
    close(adapted(a), adapted(b), atol=0.0)
    hist = jnp.array([0.5, 0.5, 1.0, 1.0, 0.0, 0.0])  # (h - min) / (max - min), flattened time-major
    task = jnp.array([0.5, 1.0])  # (t + 2) / 4, clipped to [0, 1]
    yt = jnp.stack([raw[:, 0], 1.0 / (1.0 + raw[:, 1])], -1)  # identity scalers; metric 1 inverted
    close(b.history[:4], jnp.broadcast_to(hist, (4, 6)))
    close(b.task[:4], jnp.broadcast_to(task, (4, 2)))
    close(b.y[:4], yt)
    # and the adapted net equals Adam on the four points, written out by hand
    close(adapted(a), hand_adam(params, jax.grad(lambda p: hand_loss(net, p, x, yt, task, hist)), 1e-3, 5),
          atol=1e-5)


def test_inner_masks_draw_k_valid_points():
    valid = jnp.array([True] * 10 + [False] * 6)
    masks = np.asarray(jax.jit(jax.vmap(lambda k: inner_masks(k, valid, 5)))(jax.random.split(jax.random.PRNGKey(0),
                                                                                                 400)))
    counts = masks.sum(-1)  # (400 tasks, 5 steps)
    assert not masks[..., 10:].any()
    assert np.all(counts == counts[:, :1])  # K ~ U{1..n_valid-2}, drawn once per task
    assert set(counts[:, 0].tolist()) == set(range(1, 9))
    assert np.any(masks[:, 0] != masks[:, 1])  # a fresh subset every step


def test_meta_update_is_adam_on_phi_minus_adapted_weights():
    """Tasks whose points are all equal make every K-subset give the same gradient, so W_i is one
    hand-computed Adam step; the outer Adam step on phi - mean W_i is then computed by hand too."""
    cfg = tiny_config(hidden=(3,))
    net = ReptileNet(cfg)
    phi = init_params(cfg, jax.random.PRNGKey(4))
    rc = ReptileConfig(inner_steps=1, inner_lr=1e-2, meta_lr=1e-3, tasks_per_step=2)
    x = jnp.array([[0.2, 0.7], [0.9, 0.1]])
    y = jnp.array([[1.0, -1.0], [0.5, 2.0]])
    batch = TrainData(gains=jnp.repeat(x[:, None], 4, 1), task=jnp.zeros((2, 4, 0)), history=jnp.zeros((2, 4, 0)),
                      y=jnp.repeat(y[:, None], 4, 1), valid=jnp.ones((2, 4), bool))
    step = jax.jit(make_meta_step(rc, cfg))
    import optax

    u, scores = jax.random.uniform(jax.random.PRNGKey(5), (2,)), jax.random.uniform(jax.random.PRNGKey(6), (2, 1, 4))
    new_phi, _, _ = step(phi, optax.adam(rc.meta_lr).init(phi), batch, u, scores)
    W = [hand_adam(phi, jax.grad(lambda p, i=i: hand_loss(net, p, x[i:i + 1], y[i:i + 1])), rc.inner_lr, 1)
         for i in range(2)]
    meta_grad = jax.tree.map(lambda p, a, b: p - (a + b) / 2, phi, *W)
    expected = hand_adam(phi, lambda p: meta_grad, rc.meta_lr, 1)
    close(new_phi, expected, atol=1e-7)
    # phi moved towards the adapted weights wherever they pulled it (coordinates with |grad| >> eps)
    for p, n, g in zip(*(jax.tree.leaves(t) for t in (phi, new_phi, meta_grad))):
        big = np.abs(np.asarray(g)) > 1e-6
        assert np.all(np.sign(np.asarray(n - p))[big] == -np.sign(np.asarray(g))[big])


# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def branin_reptile():
    """Reptile meta-trained on 100 Branin tasks x 32 points, two seeds in one vmapped call."""
    from occam_jax import dataset
    from occam_jax.model import fit_scalers
    from occam_jax.train import prepare
    from sims import get_system

    system = get_system("branin")
    data = dataset.make_task_generator(system, 32)(jax.random.split(jax.random.PRNGKey(0), 100))
    scalers = jax.jit(lambda d: fit_scalers(system, system.invert(d["metrics"]), d["history"], d["task"]))(data)
    train_data = jax.jit(lambda d, s: prepare(system, d, s))(data, scalers)
    # 4 tasks per meta-step and 70 epochs: a fast test whose every training seed finds good points
    rc = ReptileConfig.for_system("branin", meta_epochs=70, tasks_per_step=4, meta_lr=3e-3)
    train = make_reptile_train(rc, reptile_model_config(system), with_losses=True)
    models, losses = jax.vmap(train, in_axes=(0, None, None))(jax.random.split(jax.random.PRNGKey(1), 2), train_data,
                                                              scalers)
    return system, models, losses


def test_training_vmaps_over_seeds_and_learns(branin_reptile):
    _, models, losses = branin_reptile
    assert losses.shape == (2, 70)
    assert np.all(np.asarray(losses[:, -1]) < 0.5 * np.asarray(losses[:, 0]))  # MSE of scaled f falls
    assert all(not np.allclose(w[0], w[1]) for w in jax.tree.leaves(models.params))  # the seeds differ


def test_adapter_on_branin_beats_random_search(branin_reptile):
    """Nominal Branin (minimum 0.397887): the proposals average far below a uniform draw and the
    best of 10 trials is far below the expected best of 10 uniform draws (both by Monte Carlo);
    the runs go through the shared evaluation loop (propose and observe under jit of vmap)."""
    from occam_jax.evaluate import evaluate
    from sims.benchmarks import BRANIN_MINIMUM, BRANIN_NOMINAL

    system, models, _ = branin_reptile
    u = jax.random.uniform(jax.random.PRNGKey(9), (4000, 10, 2))
    f_random = system.evaluate(system.gains.denormalise(u), jnp.asarray(BRANIN_NOMINAL))
    random_mean, random_best = float(f_random.mean()), float(f_random.min(-1).mean())
    for seed in range(2):  # both trained seeds; the second call re-uses the compiled episode
        ad = reptile(jax.tree.map(lambda x: x[seed], models), SearchConfig(n_samples=512), n_trials=10)
        ep = evaluate(system, ad, np.asarray([BRANIN_NOMINAL], np.float32), jnp.zeros((1, 0)), list(range(8)), 10,
                      progress=False)
        f = ep.metrics[0, :, :, 0]  # (runs, trials)
        assert np.all(f >= BRANIN_MINIMUM - 1e-4)
        assert f.mean() < 0.25 * random_mean, (seed, f.mean(), random_mean)
        assert f.min(-1).mean() < 0.5 * random_best, (seed, f.min(-1), random_best)

