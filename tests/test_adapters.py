"""Adapters: adapt_gains and the evaluation loop are the same functions; the reliability holes stay closed."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import occam_jax
from occam_jax import AdaptConfig, Context, Observation, adapters
from occam_jax.evaluate import compile_count, episode_keys, evaluate, physics_programs
from occam_jax.model import ModelConfig, init_model
from occam_jax.search import SearchConfig
from toys import SCALERS, SYSTEM

SEARCH = SearchConfig(n_samples=64, n_previous=4, n_jitter=2, beta0=0.5, beta_step=-0.1)
CONFIG = AdaptConfig(search=SEARCH)


def _model(key=0):
    cfg = ModelConfig.for_system(SYSTEM, hidden=(8,), n_bases=3, encoder_hidden=(4,), latent_dim=2)
    return init_model(cfg, SCALERS, jax.random.PRNGKey(key))


def test_adapt_gains_in_a_python_loop_repeats_the_evaluation_episode():
    system = dataclasses.replace(SYSTEM, crash_at=1000)
    model, n_trials, theta, seed = _model(), 5, jnp.asarray([0.45]), 3
    ep = evaluate(system, CONFIG.adapter(model), np.asarray(theta)[None], jnp.zeros((1, 0)), [seed], n_trials,
                  progress=False)
    # the same robot, driven by hand through the public API with the episode's documented keys
    k_init, k_seg0, k_adapt, k_seg = episode_keys(jax.random.PRNGKey(seed), n_trials)
    task = jnp.zeros((0,))
    sim = system.init_state(theta, task, k_init)
    first = system.run_initial(theta, jnp.asarray(system.nominal_gains), task, sim, k_seg0)
    state = occam_jax.init_adapt_state(model, first.context, CONFIG)
    gains, state, _ = occam_jax.propose_gains(model, state, first.context, k_adapt[0], CONFIG)
    sim = first.state
    for t in range(n_trials):
        np.testing.assert_allclose(gains, ep.gains[0, 0, t], rtol=1e-6, atol=1e-7)
        chex.assert_trees_all_close(state.belief.mean, ep.weights[0, 0, t], rtol=1e-5, atol=1e-6)
        seg = system.run_segment(theta, gains, task, sim, k_seg[t])
        np.testing.assert_allclose(seg.metrics, ep.metrics[0, 0, t], rtol=1e-6)
        obs = Observation(gains, seg.metrics, seg.context)
        gains, state, info = occam_jax.adapt_gains(model, state, obs, k_adapt[t + 1], CONFIG)
        assert bool(info["updated"])
        sim = seg.state


def _state_and_obs(model):
    ctx = Context(jnp.ones((2, 1)), jnp.zeros((0,)))
    state = occam_jax.init_adapt_state(model, ctx, CONFIG)
    return state, ctx


@pytest.mark.parametrize("bad", ["nan_gains", "out_of_box_gains", "nan_metrics", "nan_history"])
def test_under_jit_bad_input_skips_the_update_and_keeps_proposals_finite(bad):
    model = _model()
    state, ctx = _state_and_obs(model)
    step = jax.jit(lambda s, o, k: occam_jax.adapt_gains(model, s, o, k, CONFIG))
    good = Observation(jnp.asarray([0.3]), jnp.asarray([0.1, 1.0]), ctx)
    _, state, _ = step(state, good, jax.random.PRNGKey(0))  # one real observation first
    obs = {"nan_gains": good._replace(gains=jnp.asarray([jnp.nan])),
           "out_of_box_gains": good._replace(gains=jnp.asarray([7.0])),
           "nan_history": good._replace(context=Context(jnp.full((2, 1), jnp.nan), jnp.zeros((0,)))),
           "nan_metrics": good._replace(metrics=jnp.asarray([jnp.nan, 1.0]))}[bad]
    s = state
    for k in range(6):  # more calls than the ring buffer holds
        gains, s, info = step(s, obs, jax.random.PRNGKey(k + 1))
        assert np.all(np.isfinite(gains)) and 0.0 <= float(gains[0]) <= 1.0
        assert np.all(np.isfinite(s.belief.mean)) and np.all(np.isfinite(s.belief.cov))
        assert np.all(np.isfinite(s.previous)) and np.all((s.previous >= 0) & (s.previous <= 1))
    if bad != "nan_history":
        assert not bool(info["updated"])
        np.testing.assert_array_equal(s.belief.mean, state.belief.mean)
    if bad in ("nan_gains", "out_of_box_gains"):
        assert int(s.n_previous) == int(state.n_previous)  # never entered the ring buffer
    if bad == "nan_history":  # the gains are fine but the new context is not: it is replaced by the last finite one
        assert not bool(info["context_ok"])
        np.testing.assert_array_equal(s.latent, state.latent)


def test_eager_calls_reject_bad_input_with_a_message():
    model = _model()
    state, ctx = _state_and_obs(model)
    key = jax.random.PRNGKey(0)
    good = Observation(jnp.asarray([0.3]), jnp.asarray([0.1, 1.0]), ctx)
    cases = {
        "NaN or inf": good._replace(context=Context(jnp.full((2, 1), jnp.nan), jnp.zeros((0,)))),
        "outside the gain bounds": good._replace(gains=jnp.asarray([7.0])),
        "jax.vmap": Observation(jnp.zeros((4, 1)), jnp.zeros((4, 2)), Context(jnp.ones((4, 2, 1)), jnp.zeros((4, 0)))),
        "Python list": good._replace(gains=[0.3]),
        "history": good._replace(context=Context(jnp.ones((3, 1)), jnp.zeros((0,)))),
    }
    for message, obs in cases.items():
        with pytest.raises(ValueError, match=message):
            occam_jax.adapt_gains(model, state, obs, key, CONFIG)


def test_benchmark_models_check_the_empty_history_shape(tiny_branin):
    model = tiny_branin["model"]
    state = occam_jax.init_adapt_state(model, config=CONFIG)
    obs = Observation(jnp.asarray([1.0, 5.0]), jnp.asarray([3.0]), Context(jnp.zeros((3, 0)), jnp.zeros((0,))))
    with pytest.raises(ValueError, match="history"):
        occam_jax.adapt_gains(model, state, obs, jax.random.PRNGKey(0), CONFIG)


def test_innovation_gate_skips_outliers_only():
    model = _model()
    state, ctx = _state_and_obs(model)
    gated = dataclasses.replace(CONFIG, innovation_gate=20.0)
    ad = gated.adapter(model)
    g = jnp.asarray([0.3])
    phi = model.phi_unit(g, state.task, state.latent)
    typical = model.scalers.unscale_metrics(phi.T @ state.belief.mean)  # the predicted mean: distance 0
    y_raw = lambda z: jnp.where(jnp.asarray(SYSTEM.invert_metrics), 1 / z - 1, z)  # noqa: E731  (inverse of invert)
    inlier = ad.observe(state, g, y_raw(typical), True, jax.random.PRNGKey(0))
    outlier = ad.observe(state, g, jnp.asarray([0.0, 1e4]), True, jax.random.PRNGKey(0))
    assert not np.allclose(inlier.belief.cov, state.belief.cov)  # accepted: the covariance shrank
    np.testing.assert_array_equal(outlier.belief.cov, state.belief.cov)  # rejected
    ungated = CONFIG.adapter(model).observe(state, g, jnp.asarray([0.0, 1e4]), True, jax.random.PRNGKey(0))
    assert not np.allclose(ungated.belief.cov, state.belief.cov)  # off by default


def test_a_sensitivity_grid_compiles_one_set_of_programs():
    """Other traced search settings, another seed's model and an uneven last chunk re-use the
    programs of the first evaluation: nothing new compiles."""
    model = _model()
    params, tasks = np.full((3, 1), 0.5, np.float32), jnp.zeros((3, 0))
    evaluate(SYSTEM, adapters.occam(model, SEARCH), params, tasks, [0, 1], 4, chunk=4, progress=False)
    before = compile_count()
    for b0, step, w in [(0.0, 0.0, 0.0), (1.0, -0.1, 0.0), (-1.0, 0.2, 0.0), (2.0, -0.3, 0.0)]:
        search = dataclasses.replace(SEARCH, beta0=b0, beta_step=step, survival_weight=w)
        evaluate(SYSTEM, adapters.occam(model, search), params, tasks, [0, 1], 4, chunk=4, progress=False)
    evaluate(SYSTEM, adapters.occam(_model(1), SEARCH), params, tasks, [0, 1], 4, chunk=4, progress=False)  # a new seed
    # an uneven last chunk (6 runs in chunks of 4) is padded: still no new program
    evaluate(SYSTEM, adapters.occam(model, SEARCH), params, tasks, [0, 1], 4, chunk=4, progress=False)
    assert compile_count() == before
    # another adapter kind compiles only its own programs: the physics is shared
    physics = lambda: sum(f._cache_size() for f in physics_programs(SYSTEM))  # noqa: E731
    compiled = physics()
    evaluate(SYSTEM, adapters.nominal(SYSTEM), params, tasks, [0, 1], 4, chunk=4, progress=False)
    assert physics() == compiled >= 2  # the initial segment and the trial segment (other tests may add sizes)


def test_reported_reward_uses_the_fixed_normaliser_not_the_model():
    """The same gains on the same test set score the same, whatever model ran beside them."""
    system = dataclasses.replace(SYSTEM, crash_at=1000, normaliser=((0.5, 0.0), (0.25, 1.0)))
    params, tasks = np.full((2, 1), 0.45, np.float32), jnp.zeros((2, 0))
    ep = evaluate(system, adapters.nominal(system), params, tasks, [0], 3, progress=False)
    expected = (1.0 / (1.0 + (0.5 - 0.45) ** 2) - 0.5) / 0.25  # r = (1, 0) on the normalised inverted error
    np.testing.assert_allclose(ep.reward, expected, rtol=1e-6)
