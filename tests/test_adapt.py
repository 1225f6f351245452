"""The public adapt_gains API: pure, jittable, vmappable, scannable; clear errors on bad input."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import occam_jax
from occam_jax import AdaptConfig, Context, Observation
from occam_jax.search import SearchConfig

CFG = AdaptConfig(search=SearchConfig(n_samples=512, n_previous=8, beta0=0.5, beta_step=-0.05))


def _obs(model, gains, f):
    return Observation(jnp.asarray(gains, jnp.float32), jnp.asarray([f], jnp.float32),
                       Context(jnp.zeros((0, 0)), jnp.zeros((0,))))


def _robots(system, n, key):
    g = system.gains.sample(key, (n,))
    theta = jnp.broadcast_to(jnp.asarray(system.params.train.low), (n, 6))
    return g, jax.vmap(system.evaluate)(g, theta)


def test_jit_vmap_scan_and_eager_agree(tiny_branin):
    model, system = tiny_branin["model"], tiny_branin["system"]
    n = 8
    g, f = _robots(system, n, jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    state0 = occam_jax.init_adapt_state(model, config=CFG)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), state0)
    obs = _obs(model, g, f[:, None])
    obs = Observation(obs.gains, f[:, None], Context(jnp.zeros((n, 0, 0)), jnp.zeros((n, 0))))

    eager = [occam_jax.adapt_gains(model, state0, _obs(model, g[i], f[i]), keys[i], CFG) for i in range(n)]
    batched = jax.vmap(lambda s, o, k: occam_jax.adapt_gains(model, s, o, k, CFG))(states, obs, keys)
    jitted = jax.jit(lambda s, o, k: occam_jax.adapt_gains(model, s, o, k, CFG))(state0, _obs(model, g[0], f[0]),
                                                                                   keys[0])
    for i in range(n):
        np.testing.assert_allclose(batched[0][i], eager[i][0], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(batched[1].belief.mean[i], eager[i][1].belief.mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jitted[0], eager[0][0], rtol=1e-5, atol=1e-5)

    # inside lax.scan: a closed adaptation loop on the true function, vs a Python loop of eager calls
    theta = jnp.asarray(system.params.train.high)

    def loop_body(carry, key):
        state, gains = carry
        o = _obs(model, gains, system.evaluate(gains, theta))
        new_gains, state, info = occam_jax.adapt_gains(model, state, o, key, CFG)
        return (state, new_gains), new_gains

    loop_keys = jax.random.split(jax.random.PRNGKey(2), 5)
    start = jnp.asarray(system.nominal_gains)
    _, scanned = jax.lax.scan(loop_body, (state0, start), loop_keys)
    carry, python = (state0, start), []
    for k in loop_keys:
        carry, out = loop_body(carry, k)
        python.append(out)
    np.testing.assert_allclose(scanned, np.stack(python), rtol=1e-4, atol=1e-4)


def test_gains_always_inside_bounds(tiny_branin):
    model, system = tiny_branin["model"], tiny_branin["system"]
    n = 64
    g, f = _robots(system, n, jax.random.PRNGKey(3))
    cfg = AdaptConfig(search=SearchConfig(n_samples=256, n_previous=4, refine_top_k=4, refine_steps=5))
    state0 = occam_jax.init_adapt_state(model, config=cfg)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), state0)
    obs = Observation(g, f[:, None], Context(jnp.zeros((n, 0, 0)), jnp.zeros((n, 0))))
    gains, _, _ = jax.vmap(lambda s, o, k: occam_jax.adapt_gains(model, s, o, k, cfg))(
        states, obs, jax.random.split(jax.random.PRNGKey(4), n))
    lo, hi = system.gains.arrays()
    assert np.all(gains >= lo) and np.all(gains <= hi)


def test_observation_moves_belief_and_context_only_does_not(tiny_branin):
    model = tiny_branin["model"]
    state = occam_jax.init_adapt_state(model, config=CFG)
    obs = _obs(model, [1.0, 5.0], 30.0)
    _, s1, info = occam_jax.adapt_gains(model, state, obs, jax.random.PRNGKey(0), CFG)
    assert bool(info["updated"])
    # the measurement shrinks the predicted covariance Sigma + Q (information gained)
    predicted = np.asarray(state.belief.cov + model.Q(), np.float64)
    assert np.linalg.det(np.asarray(s1.belief.cov, np.float64)) < np.linalg.det(predicted)
    assert not np.allclose(s1.belief.mean, state.belief.mean)
    frozen = AdaptConfig(search=CFG.search, adapt=False)
    _, s2, info2 = occam_jax.adapt_gains(model, state, obs, jax.random.PRNGKey(0), frozen)
    assert not bool(info2["updated"])
    np.testing.assert_array_equal(s2.belief.mean, state.belief.mean)


def test_bad_inputs_name_the_problem(tiny_branin):
    model = tiny_branin["model"]
    state = occam_jax.init_adapt_state(model, config=CFG)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="expects 2 gains"):
        occam_jax.adapt_gains(model, state, _obs(model, [1.0, 2.0, 3.0], 1.0), key, CFG)
    with pytest.raises(ValueError, match="NaN"):
        occam_jax.adapt_gains(model, state, _obs(model, [1.0, 2.0], np.nan), key, CFG)
    with pytest.raises(ValueError, match="outside the gain bounds"):
        occam_jax.adapt_gains(model, state, _obs(model, [100.0, 2.0], 1.0), key, CFG)
    with pytest.raises(ValueError, match="task"):
        occam_jax.init_adapt_state(model, Context(jnp.zeros((0, 0)), jnp.zeros((3,))))


def test_nan_under_jit_never_poisons_the_belief(tiny_branin):
    model = tiny_branin["model"]
    state = occam_jax.init_adapt_state(model, config=CFG)
    step = jax.jit(lambda s, o, k: occam_jax.adapt_gains(model, s, o, k, CFG))
    gains, new, info = step(state, _obs(model, [1.0, 2.0], np.nan), jax.random.PRNGKey(0))
    assert not bool(info["updated"])
    np.testing.assert_array_equal(new.belief.mean, state.belief.mean)
    np.testing.assert_array_equal(new.belief.cov, state.belief.cov)
    assert np.all(np.isfinite(gains))


def test_first_gains_run_at_trial_zero_then_the_search_takes_over(tiny_branin):
    from occam_jax.adapters import occam

    model, system = tiny_branin["model"], tiny_branin["system"]
    g0 = jnp.asarray([0.3, 0.7])
    plain = occam(model, CFG.search)
    warm = occam(model, CFG.search, first_gains=g0)
    ctx = Context(jnp.zeros((0, 0)), jnp.zeros((0,)))
    key = jax.random.PRNGKey(0)
    s = warm.init(ctx)
    g, s, info = jax.jit(warm.propose)(s, ctx, key)
    np.testing.assert_array_equal(g, g0)
    # the reported prediction is the model's prediction for the gains actually run
    mean, _ = occam_jax.search.reward_moments(model, s.belief, jnp.zeros(0), jnp.zeros(0), g0[None])
    np.testing.assert_allclose(info.mean_reward, mean[0], rtol=1e-6)
    s = warm.observe(s, g, jnp.full(1, 3.0), True, key)
    g1, _, _ = warm.propose(s, ctx, key)
    p = plain.observe(plain.init(ctx), g, jnp.full(1, 3.0), True, key)
    np.testing.assert_allclose(g1, plain.propose(p, ctx, key)[0])  # from trial 1 on: the plain search
    assert not np.allclose(g1, g0)


def test_info_says_whether_the_safe_mode_is_on(tiny_branin):
    """Every safe-mode constraint turns ``info["safe_mode"]`` on, and ``paper()`` turns it off; a survival
    constraint on a model without a survival metric (Branin) is an error naming it."""
    model, system = tiny_branin["model"], tiny_branin["system"]
    g, f = _robots(system, 1, jax.random.PRNGKey(0))
    for search in (SearchConfig(n_samples=64, n_previous=4, improve_kappa=1.0),
                   SearchConfig(n_samples=64, n_previous=4, trust_radius=0.2),
                   SearchConfig(n_samples=64, n_previous=4, trust_radius=0.2, best_margin=0.0)):
        for cfg, on in ((AdaptConfig(search=search), True), (AdaptConfig(search=search.paper()), False)):
            state = occam_jax.init_adapt_state(model, config=cfg)
            _, _, info = occam_jax.adapt_gains(model, state, _obs(model, g[0], f[0]), jax.random.PRNGKey(1), cfg)
            assert bool(info["safe_mode"]) == on
    cfg = AdaptConfig(search=SearchConfig(n_samples=64, n_previous=4, survival_drop=0.0))
    with pytest.raises(ValueError, match="survival_drop"):
        occam_jax.adapt_gains(model, occam_jax.init_adapt_state(model, config=cfg), _obs(model, g[0], f[0]),
                              jax.random.PRNGKey(1), cfg)
