"""LK-GP adapter: its GP is the closed-form posterior of the valid data, invalid data never enter,
exploration uses the network's mean, and it runs under jit, vmap and the evaluation loop, on one CPU
device or two."""
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occam_jax.baselines import gp
from occam_jax.baselines.lkgp import lk_gp
from occam_jax.evaluate import evaluate
from occam_jax.model import ModelConfig, Scalers, init_model
from occam_jax.search import SearchConfig, candidates
from sims import get_system
from toys import SCALERS, SYSTEM, Recorder

SEARCH = SearchConfig(n_samples=64, n_previous=4, n_jitter=2, beta0=1.0, beta_step=0.0)
# the adapter is a traced argument: one compile per adapter kind, shared by the tests below
observe = jax.jit(lambda adapter, *args: adapter.observe(*args))
propose = jax.jit(lambda adapter, *args: adapter.propose(*args))
moments = jax.jit(lambda adapter, state, feats: adapter.gp_moments(state, feats))


def make(model, guaranteed=True):
    return lk_gp(model, 8, SEARCH, n_explore=2, fit_steps=20, guaranteed=guaranteed)


def branin_model():
    """Branin and a random phase-1 network with a fixed last layer."""
    system = get_system("branin")
    cfg = ModelConfig.for_system(system, hidden=(8,), n_bases=3)
    lo, hi = system.gains.arrays()
    scalers = Scalers(lo, hi, jnp.asarray([50.0]), jnp.asarray([40.0]), jnp.zeros(0), jnp.zeros(0), jnp.zeros(()),
                      jnp.ones(()))
    model = init_model(cfg, scalers, jax.random.PRNGKey(0))
    model = model.replace(last_layer=jnp.asarray([1.0, -0.5, 0.7]))
    return system, model


@pytest.fixture(scope="module")
def branin():
    return branin_model()


def _observe_all(adapter, state, gains, metrics, valid):
    for g, m, v in zip(gains, metrics, valid):
        state = observe(adapter, state, jnp.asarray(g, jnp.float32), jnp.asarray(m, jnp.float32), jnp.asarray(v),
                        jax.random.PRNGKey(0))
    return state


def test_gp_is_the_closed_form_posterior_of_the_valid_observations(branin):
    system, model = branin
    adapter = make(model)
    state = adapter.init(system.empty_context(), None)
    rng = np.random.default_rng(0)
    gains = rng.uniform(0, 1, (6, 2)).astype(np.float32)
    f = rng.uniform(1, 100, (6, 1)).astype(np.float32)
    valid = np.array([True, False, True, True, False, True])
    f[4] = np.nan
    state = _observe_all(adapter, state, gains, f, valid)
    assert int(state.n_obs) == 4 and int(state.trial) == 6
    # the GP's data: phase-1 features of the valid gains, reward = -(f - 50) / 40
    feats = np.asarray(jnp.einsum("nbm,b->nm", model.phi_unit(jnp.asarray(gains[valid]), jnp.zeros(0), jnp.zeros(0)),
                                  model.last_layer))
    np.testing.assert_allclose(state.feats[:4], feats, rtol=1e-5)
    np.testing.assert_allclose(state.target[:4], -(f[valid, 0] - 50) / 40, rtol=1e-5)
    # features scaled to [-0.95, 0.95] by their overall min and max (ScaleToBounds)
    lo, hi = feats.min(), feats.max()
    x = (feats - lo) / (hi - lo) * 1.9 - 0.95
    # the adapter's predictions = the dense formulas with its fitted hyperparameters
    hp = state.gp
    ls, os_, noise, c = (np.asarray(v, np.float64) for v in (hp.lengthscale(), hp.outputscale(), hp.noise(),
                                                               hp.constant))
    test_g = rng.uniform(0, 1, (5, 2)).astype(np.float32)
    test_f = np.asarray(adapter.features(jnp.asarray(test_g), jnp.zeros(0), jnp.zeros(0)))
    xs = (test_f - lo) / (hi - lo) * 1.9 - 0.95
    r = np.sqrt(((x[:, None] - x[None]) ** 2 / ls**2).sum(-1))
    K = os_ * (1 + np.sqrt(5) * r + 5 * r**2 / 3) * np.exp(-np.sqrt(5) * r) + noise * np.eye(4)
    rs = np.sqrt(((x[:, None] - xs[None]) ** 2 / ls**2).sum(-1))
    ks = os_ * (1 + np.sqrt(5) * rs + 5 * rs**2 / 3) * np.exp(-np.sqrt(5) * rs)
    y = -(f[valid, 0] - 50) / 40
    mean_ref = c + ks.T @ np.linalg.solve(K, y - c)
    var_ref = os_ - np.einsum("ij,ij->j", ks, np.linalg.solve(K, ks))
    mean, var = moments(adapter, state, jnp.asarray(test_f))
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(var, var_ref, rtol=1e-2, atol=1e-5)
    # the hyperparameters are the MAP fit on exactly those four points
    ref_hp = jax.jit(gp.fit_map, static_argnums=(3, 4))(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32),
                                                         jnp.ones(4, bool), 20, adapter.config.lr)
    for a, b in zip(jax.tree.leaves(state.gp), jax.tree.leaves(ref_hp)):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)


def test_invalid_observations_leave_the_belief_unchanged(branin):
    system, model = branin
    adapter = make(model)
    state = _observe_all(adapter, adapter.init(system.empty_context(), None), [[0.2, 0.3]], [[10.0]], [True])
    cases = [([0.5, 0.5], [3.0], False), ([0.5, 0.5], [np.nan], True), ([0.5, 0.5], [np.inf], True),
             ([1.5, 0.5], [3.0], True), ([np.nan, 0.5], [3.0], True)]
    for g, m, v in cases:
        new = _observe_all(adapter, state, [g], [m], [v])
        assert int(new.trial) == int(state.trial) + 1
        for name in ("feats", "target", "mask", "n_obs", "gp"):
            for a, b in zip(jax.tree.leaves(getattr(new, name)), jax.tree.leaves(getattr(state, name))):
                np.testing.assert_array_equal(a, b)
    # out-of-box or non-finite gains never enter the previous optima either
    new = _observe_all(adapter, state, [[np.nan, 0.5]], [[3.0]], [True])
    np.testing.assert_array_equal(new.previous_valid, state.previous_valid)


def test_exploration_trials_maximise_the_network_mean_then_the_gp(branin):
    system, model = branin
    adapter = make(model, guaranteed=False)
    ctx = system.empty_context()
    state = adapter.init(ctx, None)
    key = jax.random.PRNGKey(3)
    pts, _ = candidates(key, 2, state.previous, jnp.zeros_like(state.previous_valid), adapter.search)
    pts = pts[:SEARCH.n_samples]  # guaranteed=False: the uniform candidates only
    net = np.asarray(adapter.features(pts, jnp.zeros(0), jnp.zeros(0)) @ jnp.asarray([-1.0]))
    g, _, info = propose(adapter, state, ctx, key)
    np.testing.assert_allclose(g, pts[np.argmax(net)])
    assert float(info.std_reward) == 0.0
    state = _observe_all(adapter, state, [[0.1, 0.9], [0.8, 0.2]], [[30.0], [5.0]], [True, True])
    g, _, info = propose(adapter, state, ctx, key)  # trial 2: the GP's upper confidence bound
    mean, var = moments(adapter, state, adapter.features(pts, jnp.zeros(0), jnp.zeros(0)))
    ucb = np.asarray(mean + 1.0 * jnp.sqrt(var))
    np.testing.assert_allclose(g, pts[np.argmax(ucb)])
    assert float(info.std_reward) > 0.0


def test_a_crash_ends_learning_in_the_evaluation_loop():
    cfg = ModelConfig.for_system(SYSTEM, hidden=(8,), n_bases=3, encoder_hidden=(4,), latent_dim=2)
    model = init_model(cfg, SCALERS, jax.random.PRNGKey(0)).replace(last_layer=jnp.ones(3))
    ep = evaluate(SYSTEM, Recorder(make(model)), np.full((1, 1), 0.5, np.float32),
                  jnp.zeros((1, 0)), [0], 6, progress=False)
    # segment 3 (trial 2) crashes: trials 0 and 1 are the only observations, ever
    np.testing.assert_array_equal(ep.crashed[0, 0], [False, False, True, False, False, False])
    n_data = ep.weights[0, 0].sum(-1)  # data before each trial's proposal
    np.testing.assert_array_equal(n_data, [0, 1, 2, 2, 2, 2])


def test_runs_under_jit_vmap_and_the_evaluation_loop_on_branin(branin):
    system, model = branin
    adapter = make(model)
    params = np.asarray(system.params.sample_ood(jax.random.PRNGKey(1), (3,), joint_side=True))
    ep = evaluate(system, adapter, params, jnp.zeros((3, 0)), [0, 1], 8, progress=False)
    assert ep.metrics.shape == (3, 2, 8, 1)
    assert np.all(np.isfinite(ep.metrics)) and np.all(np.isfinite(ep.predicted))
    lo, hi = system.gains.arrays()
    assert np.all((ep.gains >= np.asarray(lo) - 1e-5) & (ep.gains <= np.asarray(hi) + 1e-5))
    # the GP learns: after 8 trials the best value found beats the family's mean over the box (~54)
    g = system.gains.sample(jax.random.PRNGKey(2), (4096,))
    uniform = jax.vmap(lambda p: system.evaluate(g, p))(jnp.asarray(params))
    assert ep.metrics[..., 0].min(-1).mean() < float(jnp.mean(uniform))
    # the seeds differ (vmapped keys reach the candidates)
    assert not np.allclose(ep.gains[:, 0], ep.gains[:, 1])


def many_candidates_run(chunk: int) -> dict:
    """4 test parameters x 2 seeds x 6 trials on Branin with over 2000 candidates, ``chunk`` runs per call:
    gains (4, 2, 6, 2), reward and predicted (4, 2, 6), and the device count."""
    system, model = branin_model()
    search = SearchConfig(n_samples=2048, n_previous=32, n_jitter=5, beta0=1.0, beta_step=0.0)
    params = np.asarray(system.params.sample_ood(jax.random.PRNGKey(1), (4,), joint_side=True))
    ep = evaluate(system, lk_gp(model, 6, search, n_explore=2, fit_steps=20), params, jnp.zeros((4, 0)), [0, 1], 6,
                  chunk=chunk, progress=False)
    return dict(gains=ep.gains, reward=ep.reward, predicted=ep.predicted, n=jax.device_count())


TWO_DEVICES = textwrap.dedent("""
    import sys
    import numpy as np
    sys.path[:0] = [{root!r}, {tests!r}]
    from test_lkgp import many_candidates_run
    np.savez({out!r}, **many_candidates_run(8))
""")


@pytest.mark.slow  # about 30 s; `make test-dist`
def test_two_cpu_devices_of_one_process_give_the_one_device_numbers(tmp_path):
    # each device's GP solves are a batch of 4 (6, 6) x (6, K) solves, which jaxlib's LAPACK kernel splits
    # into tasks on the intra-op thread pool that the two devices share (occam_jax.cpu_linalg)
    tests = os.path.dirname(os.path.abspath(__file__))
    out = tmp_path / "two.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    script = TWO_DEVICES.format(root=os.path.dirname(tests), tests=tests, out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", script], env=env)
    try:
        one = many_candidates_run(4)  # as many runs per call as each of the two devices gets
        assert proc.wait(timeout=300) == 0
    finally:  # a stalled run is stopped
        proc.kill()
    two = np.load(out)
    assert int(one["n"]) == 1 and int(two["n"]) == 2
    for k in ("gains", "reward", "predicted"):
        np.testing.assert_allclose(one[k], two[k], rtol=1e-5, atol=1e-6, err_msg=k)
