"""The search objective: reward moments against the closed form, and the survival term."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occam_jax.filter import Belief
from occam_jax.model import ModelConfig, Scalers, init_model
from occam_jax.search import (SearchConfig, _score, best_centred, candidates, check_survival, near_best,
                              objective_weights, reward_moments, search, select)

B, M, G = 4, 3, 2


def _model(survival_metric=2):
    cfg = ModelConfig(gain_dim=G, n_metrics=M, hidden=(8,), n_bases=B, cost_weights=(0.7, 0.3, 0.0),
                      invert_metrics=(True, True, False), survival_metric=survival_metric)
    scalers = Scalers(gain_low=jnp.zeros(G), gain_high=jnp.ones(G), metric_mean=jnp.array([0.5, 0.2, 0.6]),
                      metric_std=jnp.array([0.3, 0.1, 0.4]), history_min=jnp.zeros(0), history_max=jnp.zeros(0),
                      task_min=jnp.zeros(()), task_max=jnp.ones(()))
    return init_model(cfg, scalers, jax.random.PRNGKey(0))


def _belief(key):
    k1, k2 = jax.random.split(key)
    A = jax.random.normal(k2, (B, B))
    return Belief(jax.random.normal(k1, (B,)), A @ A.T + 0.1 * jnp.eye(B))


def test_reward_moments_match_the_closed_form():
    model, belief = _model(), _belief(jax.random.PRNGKey(1))
    g = jax.random.uniform(jax.random.PRNGKey(2), (16, G))
    task, latent = jnp.zeros(0), jnp.zeros(0)
    mean, std = reward_moments(model, belief, task, latent, g)
    phi = np.asarray(model.phi_unit(g, task, latent), np.float64)  # (N, B, M)
    r = np.asarray(model.config.cost_weights)
    for n in range(16):
        v = phi[n] @ r  # r . y = (Phi r) . w
        np.testing.assert_allclose(mean[n], v @ np.asarray(belief.mean), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(std[n], np.sqrt(v @ np.asarray(belief.cov) @ v), rtol=1e-4, atol=1e-5)


def test_survival_term_adds_the_predicted_survival_probability():
    """score(w_s) - score(0) = w_s * (P(survive) - its training mean), P in raw (0..1) units."""
    model, belief = _model(), _belief(jax.random.PRNGKey(3))
    g = jax.random.uniform(jax.random.PRNGKey(4), (32, G))
    task, latent = jnp.zeros(0), jnp.zeros(0)
    w_s = 2.5
    s0, mean0, *_ = _score(model, belief, task, latent, 0.0, g, SearchConfig().hyper())
    s1, mean1, *_ = _score(model, belief, task, latent, 0.0, g, SearchConfig(survival_weight=w_s).hyper())
    y_scaled = jnp.einsum("nbm,b->nm", model.phi_unit(g, task, latent), belief.mean)
    p_survive = model.scalers.unscale_metrics(y_scaled)[:, 2]
    np.testing.assert_allclose(s1 - s0, w_s * (p_survive - 0.6), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(mean1, mean0)  # the reported prediction stays the reward r . y
    np.testing.assert_allclose(objective_weights(model, w_s), [0.7, 0.3, w_s * 0.4], rtol=1e-6)


def test_a_large_survival_weight_picks_the_safest_candidate():
    model, belief = _model(), _belief(jax.random.PRNGKey(5))
    cfg = SearchConfig(n_samples=256, n_previous=1, n_jitter=0, survival_weight=1e4)
    prev, prev_ok = jnp.zeros((1, G)), jnp.zeros(1, bool)
    g, info = search(model, belief, jnp.zeros(0), jnp.zeros(0), prev, prev_ok, 0.0, jax.random.PRNGKey(6), cfg)
    pts, _ = candidates(jax.random.PRNGKey(6), G, prev, prev_ok, cfg)
    y = jnp.einsum("nbm,b->nm", model.phi_unit(pts, jnp.zeros(0), jnp.zeros(0)), belief.mean)
    np.testing.assert_allclose(g, pts[jnp.argmax(y[:, 2])])


def test_survival_weight_without_a_survival_metric_is_an_error():
    model = _model(survival_metric=None)
    with pytest.raises(ValueError, match="survival metric"):
        check_survival(model, SearchConfig(survival_weight=1.0))
    with pytest.raises(ValueError, match="survival metric"):
        check_survival(model, SearchConfig(min_survival=0.9))


def test_chance_constraint_picks_the_best_eligible_candidate_or_the_safest():
    score = jnp.asarray([5.0, 4.0, 3.0, 2.0, 9.0])
    p_low = jnp.asarray([0.2, 0.95, 0.91, 0.99, 0.5])
    valid = jnp.asarray([True, True, True, True, False])
    best, fallback = select(score, valid, p_low, 0.9)
    assert int(best) == 1 and not bool(fallback)  # 0 scores higher but is unsafe; 4 is not a candidate
    best, fallback = select(score, valid, p_low, 0.999)  # nobody is safe enough: the safest valid one
    assert int(best) == 3 and bool(fallback)
    best, fallback = select(score, valid, p_low, 0.0)  # off: the plain argmax over valid candidates
    assert int(best) == 0 and not bool(fallback)


def test_search_never_returns_a_candidate_below_the_survival_threshold():
    model, belief = _model(), _belief(jax.random.PRNGKey(7))
    cfg = SearchConfig(n_samples=512, n_previous=1, n_jitter=0, min_survival=0.6, survival_kappa=0.5)
    prev, prev_ok = jnp.zeros((1, G)), jnp.zeros(1, bool)
    for k in range(5):
        g, info = search(model, belief, jnp.zeros(0), jnp.zeros(0), prev, prev_ok, 0.3, jax.random.PRNGKey(k), cfg)
        pts, valid = candidates(jax.random.PRNGKey(k), G, prev, prev_ok, cfg)
        pts, valid = np.asarray(pts), np.asarray(valid)
        pts = pts[valid]
        phi = model.phi_unit(pts, jnp.zeros(0), jnp.zeros(0))
        e = np.eye(3)[2]
        m = np.einsum("nbm,m,b->n", phi, e, belief.mean)
        v = np.einsum("nbm,m->nb", phi, e)
        s = np.sqrt(np.einsum("nb,bc,nc->n", v, belief.cov, v))
        sd, mu = float(model.scalers.metric_std[2]), float(model.scalers.metric_mean[2])
        p_low = np.clip(m * sd + mu - 0.5 * s * sd, 0, 1)  # the lower bound, written out
        chosen = int(np.argmin(np.abs(pts - g).sum(-1)))
        if (p_low >= 0.6).any():
            assert p_low[chosen] >= 0.6 - 1e-5 and not bool(info.fallback)
        else:
            assert bool(info.fallback) and np.isclose(p_low[chosen], p_low.max(), atol=1e-5)


def test_safe_set_samples_stay_within_the_radius_of_a_safe_anchor():
    from occam_jax.search import safe_samples

    anchors = jnp.asarray([[0.1, 0.1], [0.8, 0.5], [0.5, 0.5]])
    ok = jnp.asarray([True, True, False])
    pts = safe_samples(jax.random.PRNGKey(0), 2000, anchors, ok, 0.05)
    dist = np.abs(np.asarray(pts)[:, None, :] - np.asarray(anchors)[None, :2, :]).max(-1).min(-1)
    assert np.all(dist <= 0.05 + 1e-6)
    near = np.abs(np.asarray(pts)[:, None, :] - np.asarray(anchors)[None, :2, :]).max(-1).argmin(-1)
    assert 0.4 < near.mean() < 0.6  # both safe anchors are used
    free = safe_samples(jax.random.PRNGKey(0), 2000, anchors, jnp.zeros(3, bool), 0.05)  # none safe yet
    assert np.asarray(free).std(0).min() > 0.25  # uniform over the box


@pytest.mark.parametrize("shape", [(1,), (3, 5), (2048, 2), (333, 6)])
def test_uniform_draws_are_jax_random_uniform_bit_for_bit(shape):
    """Raw and typed keys, eagerly, jitted and vmapped over keys."""
    from occam_jax.search import uniform_draws

    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    for key in (keys[0], jax.random.key(7)):
        np.testing.assert_array_equal(uniform_draws(key, shape), jax.random.uniform(key, shape))
    got = jax.jit(jax.vmap(lambda k: uniform_draws(k, shape)))(keys)
    np.testing.assert_array_equal(got, jax.vmap(lambda k: jax.random.uniform(k, shape))(keys))


def test_safe_set_samples_with_a_traced_radius():
    """Radius 1 gives the plain uniform draws of the sampler's key; a smaller one stays near a safe anchor,
    also when the radius is batched under vmap."""
    from occam_jax.search import safe_samples

    anchors = jnp.asarray([[0.1, 0.1], [0.8, 0.5], [0.5, 0.5]])
    ok = jnp.asarray([True, True, False])
    key = jax.random.PRNGKey(1)
    draw = jax.jit(lambda r: safe_samples(key, 500, anchors, ok, r))
    np.testing.assert_array_equal(draw(jnp.float32(1.0)), jax.random.uniform(jax.random.split(key)[1], (500, G)))
    for pts in (draw(jnp.float32(0.05)), jax.vmap(draw)(jnp.asarray([0.05, 1.0]))[0]):
        dist = np.abs(np.asarray(pts)[:, None, :] - np.asarray(anchors)[None, :2, :]).max(-1).min(-1)
        assert np.all(dist <= 0.05 + 1e-6)


def test_the_safe_set_grows_only_from_gains_that_ran_without_a_crash():
    """Toy robot: crashes when g > 0.6.  Every proposal lies within the trust radius of the warm-start
    gains or of gains that ran safely before it; crashed gains never become centres."""
    import dataclasses as dc

    from occam_jax import adapters
    from occam_jax.evaluate import evaluate
    from occam_jax.model import init_model
    from toys import SCALERS, SYSTEM, CountingSystem

    @dc.dataclass(frozen=True)
    class Cliff(CountingSystem):
        def run_segment(self, params, gains, task, state, key):
            seg = super().run_segment(params, gains, task, state, key)
            return seg._replace(crashed=gains[0] > 0.6)

    system = Cliff(**{f.name: getattr(SYSTEM, f.name) for f in dc.fields(SYSTEM)})
    cfg = ModelConfig.for_system(system, hidden=(8,), n_bases=3, encoder_hidden=(4,), latent_dim=2)
    model = init_model(cfg, SCALERS, jax.random.PRNGKey(0))
    radius = 0.08
    ad = adapters.occam(model, SearchConfig(n_samples=64, n_previous=16, n_jitter=0, beta0=2.0, trust_radius=radius),
                        first_gains=jnp.asarray([0.2]))
    ep = evaluate(system, ad, np.full((4, 1), 0.5, np.float32), jnp.zeros((4, 0)), [0, 1], 12, progress=False)
    g = ep.gains[..., 0]  # (R, S, T)
    for run in g.reshape(-1, g.shape[-1]):
        safe = [0.2]
        for gi in run:
            assert min(abs(gi - c) for c in safe) <= radius + 1e-6
            if gi <= 0.6:
                safe.append(gi)
            else:
                break  # the run crashed: nothing after it is observed


class KnownSurvival:
    """A toy model with known predictions: reward y0 = g0 and survival probability y1 = 1 - g0, exactly
    (two bases, one per metric, weights 1 with zero covariance unless a belief says otherwise)."""

    def __init__(self):
        from types import SimpleNamespace

        self.config = SimpleNamespace(gain_dim=2, n_metrics=2, cost_weights=(1.0, 0.0), survival_metric=1)
        self.scalers = SimpleNamespace(metric_mean=jnp.zeros(2), metric_std=jnp.ones(2))

    def phi_unit(self, g, task, latent):
        phi = jnp.zeros(g.shape[:1] + (2, 2))
        return phi.at[:, 0, 0].set(g[:, 0]).at[:, 1, 1].set(1.0 - g[:, 0])


_KNOWN = KnownSurvival()
_SIZES = SearchConfig(n_samples=128, n_previous=32, n_jitter=0)  # one compiled search for every setting below


@jax.jit
def _jit_known_search(hyper, previous, previous_valid, previous_safe, key, belief, anchors, anchor_ok):
    return search(_KNOWN, belief, jnp.zeros(0), jnp.zeros(0), previous, previous_valid, 0.0, key, _SIZES, hyper,
                  safe_anchors=anchors, safe_ok=anchor_ok, previous_safe=previous_safe)


def _known_search(key, previous_safe, belief=None, trust_radius=1.0, **hyper):
    """Search the toy model with gains [0.6, 0.5] and [0.2, 0.5] run before (``previous_safe``: which survived)."""
    prev = jnp.zeros((32, 2)).at[:2].set(jnp.asarray([[0.6, 0.5], [0.2, 0.5]]))
    valid = jnp.arange(32) < 2
    safe = valid & jnp.zeros(32, bool).at[:2].set(jnp.asarray(previous_safe))
    belief = Belief(jnp.ones(2), jnp.zeros((2, 2))) if belief is None else belief
    h = dataclasses.replace(_SIZES, trust_radius=trust_radius, **hyper).hyper()
    g, info = _jit_known_search(h, prev, valid, safe, key, belief, prev, safe)
    pts, ok = candidates(key, 2, prev, valid, _SIZES, prev, safe, trust_radius)  # the same candidates
    return g, info, np.asarray(pts)[np.asarray(ok)]


def test_chance_constraint_on_known_survival_probabilities():
    """P(survive) = 1 - g0 and reward = g0: the best eligible gains sit just inside g0 <= 1 - threshold;
    with no eligible candidate the fallback is the safest gains that already ran without a crash."""
    for k in range(2):
        g, info, pts = _known_search(jax.random.PRNGKey(k), [True, False], min_survival=0.7)
        eligible = pts[1.0 - pts[:, 0] >= 0.7]
        assert 1.0 - g[0] >= 0.7 - 1e-6 and not bool(info.fallback)
        np.testing.assert_allclose(g[0], eligible[:, 0].max(), atol=1e-6)  # the best of the eligible ones
        np.testing.assert_allclose(info.p_survive, 1.0 - g[0], atol=1e-6)
    # threshold 1: nobody qualifies; fall back to the known-safe gains (0.6), not the unproven safer 0.2
    g, info, _ = _known_search(jax.random.PRNGKey(0), [True, False], min_survival=1.0)
    np.testing.assert_allclose(g, [0.6, 0.5])
    assert bool(info.fallback)
    # nothing known safe yet: the candidate with the highest predicted survival
    g, info, pts = _known_search(jax.random.PRNGKey(0), [False, False], min_survival=1.0)
    np.testing.assert_allclose(g[0], pts[:, 0].min(), atol=1e-6)
    # kappa: the lower bound (1 - g0)(1 - kappa * 0.2) must reach the threshold
    g, _, _ = _known_search(jax.random.PRNGKey(0), [True, False], min_survival=0.7, survival_kappa=1.0,
                            belief=Belief(jnp.ones(2), jnp.diag(jnp.asarray([0.0, 0.04]))))
    assert (1.0 - g[0]) * 0.8 >= 0.7 - 1e-6 and (1.0 - g[0]) < 0.9


def test_survival_drop_constraint_on_known_survival_probabilities():
    """P(survive) = 1 - g0 and reward = g0, incumbent g0 = 0.2 (P = 0.8, the only gains that survived): a
    candidate may lose at most ``survival_drop`` of survival probability, so the best eligible gains are the
    largest g0 <= 0.2 + drop; with the lower bound at kappa stds (std 0.2 |dP|) the limit is
    g0 <= 0.2 + drop / 1.2.  With nothing that survived the constraint is inactive."""
    for k in range(2):
        g, info, pts = _known_search(jax.random.PRNGKey(k), [False, True], survival_drop=0.1)
        np.testing.assert_allclose(g[0], pts[pts[:, 0] <= 0.3 + 1e-6, 0].max(), atol=1e-6)
        assert not bool(info.fallback)
    g, info, pts = _known_search(jax.random.PRNGKey(0), [False, True], survival_drop=0.05, survival_kappa=1.0,
                                 belief=Belief(jnp.ones(2), jnp.diag(jnp.asarray([0.0, 0.04]))))
    np.testing.assert_allclose(g[0], pts[pts[:, 0] <= 0.2 + 0.05 / 1.2 + 1e-6, 0].max(), atol=1e-6)
    # drop 0 with a very uncertain survival: no candidate qualifies, so the incumbent runs again
    g, info, _ = _known_search(jax.random.PRNGKey(0), [False, True], survival_drop=0.0, survival_kappa=100.0,
                               belief=Belief(jnp.ones(2), jnp.diag(jnp.asarray([0.0, 0.04]))))
    np.testing.assert_allclose(g, [0.2, 0.5], atol=1e-6)
    assert bool(info.fallback)
    g, _, pts = _known_search(jax.random.PRNGKey(0), [False, False], survival_drop=0.0)  # inactive
    np.testing.assert_allclose(g[0], pts[:, 0].max(), atol=1e-6)
    with pytest.raises(ValueError, match="survival_drop"):
        SearchConfig(survival_drop=-0.1)
    assert SearchConfig(survival_drop=0.0).safe_mode and not SearchConfig(survival_drop=0.0).paper().safe_mode


class ScaledKnownSurvival(KnownSurvival):
    """``KnownSurvival`` with the survival metric standardised (mean 0.3, std 0.5): still P(survive) = 1 - g0."""

    def __init__(self):
        super().__init__()
        self.scalers.metric_mean = jnp.asarray([0.0, 0.3])
        self.scalers.metric_std = jnp.asarray([1.0, 0.5])

    def phi_unit(self, g, task, latent):
        return super().phi_unit(g, task, latent).at[:, 1, 1].set((0.7 - g[:, 0]) / 0.5)


@jax.jit
def _jit_scaled_search(hyper, key, belief):
    prev = jnp.zeros((32, 2)).at[:2].set(jnp.asarray([[0.6, 0.5], [0.2, 0.5]]))
    ok = jnp.arange(32) < 2  # both ran without a crash
    g, info = search(ScaledKnownSurvival(), belief, jnp.zeros(0), jnp.zeros(0), prev, ok, 0.0, key, _SIZES, hyper,
                     safe_anchors=prev, safe_ok=ok, previous_safe=ok)
    pts, valid = candidates(key, 2, prev, ok, _SIZES, prev, ok, 1.0)  # the same candidates
    return g, info, pts, valid


def test_survival_drop_in_probability_units_with_the_incumbent_as_fallback():
    """Both previous gains survived; the incumbent is the better-rewarded 0.6 (P = 0.4).  A drop of 0.1 in
    probability admits g0 <= 0.7 (0.65 if the metric's scale were ignored); combined with the improvement
    constraint (g0 > 0.6) the drop is what binds.  With no candidate eligible the fallback is the incumbent,
    not the safer 0.2."""
    certain = Belief(jnp.ones(2), jnp.zeros((2, 2)))

    def run(belief=certain, **hyper):
        g, info, pts, ok = _jit_scaled_search(dataclasses.replace(_SIZES, **hyper).hyper(), jax.random.PRNGKey(3),
                                              belief)
        return np.asarray(g), info, np.asarray(pts)[np.asarray(ok)]

    for hyper in (dict(survival_drop=0.1), dict(survival_drop=0.1, improve_kappa=0.0)):
        g, info, pts = run(**hyper)
        np.testing.assert_allclose(g[0], pts[pts[:, 0] <= 0.7 + 1e-6, 0].max(), atol=1e-6)
        assert g[0] > 0.65 + 1e-3 and not bool(info.fallback)
        np.testing.assert_allclose(info.p_survive, 1.0 - g[0], atol=1e-5)
    g, info, _ = run(belief=Belief(jnp.ones(2), jnp.diag(jnp.asarray([0.0, 0.04]))), survival_drop=0.0,
                     survival_kappa=100.0)
    np.testing.assert_allclose(g, [0.6, 0.5], atol=1e-6)
    assert bool(info.fallback)


def test_survival_constraints_need_a_survival_metric():
    with pytest.raises(ValueError, match="survival_drop"):
        check_survival(_model(survival_metric=None), SearchConfig(survival_drop=0.0))
    check_survival(_model(survival_metric=None), SearchConfig(improve_kappa=1.0))  # needs no survival metric


def test_safe_set_expansion_never_leaves_the_known_safe_region():
    """Known safe region g0 <= 0.5 (P(survive) = 1 - g0 >= 0.5), reward = g0 pulls towards its edge.
    Starting from one safe gain, the trust region + chance constraint expand towards the edge and
    never step outside it; every proposal lies within the radius of gains already run."""
    hyper = dataclasses.replace(_SIZES, min_survival=0.5, trust_radius=0.1).hyper()
    belief = Belief(jnp.ones(2), jnp.zeros((2, 2)))
    run = [jnp.asarray([0.05, 0.5])]
    for k in range(12):
        prev = jnp.zeros((32, 2)).at[:len(run)].set(jnp.stack(run))
        ok = jnp.arange(32) < len(run)  # every gain run so far survived (asserted below)
        g, _ = _jit_known_search(hyper, prev, ok, ok, jax.random.PRNGKey(k), belief, prev, ok)
        assert float(g[0]) <= 0.5 + 1e-6
        assert min(float(jnp.abs(g - a).max()) for a in run) <= 0.1 + 1e-6  # inside the current safe set
        run.append(g)
    assert float(run[-1][0]) > 0.4  # it did expand, from 0.05 to near the edge


def test_paper_is_the_search_with_the_safe_mode_off():
    safe = SearchConfig(min_survival=0.8, survival_kappa=1.0, trust_radius=0.2, survival_weight=3.0, beta0=-0.5)
    assert safe.safe_mode and not safe.paper().safe_mode
    assert safe.paper() == SearchConfig(survival_weight=3.0, beta0=-0.5)


def _brute_force(model, belief, pts, valid, beta):
    """The best valid candidate by the score formula written out in numpy (no survival terms)."""
    phi = np.asarray(model.phi_unit(pts, jnp.zeros(0), jnp.zeros(0)), np.float64)
    v = phi @ np.asarray(model.config.cost_weights)  # (N, B)
    score = v @ np.asarray(belief.mean) + beta * np.sqrt(np.einsum("nb,bc,nc->n", v, np.asarray(belief.cov), v))
    return np.asarray(pts)[np.argmax(np.where(np.asarray(valid), score, -np.inf))]


def test_shared_candidates_give_every_robot_the_first_robots_uniform_draws():
    """Under vmap robot i searches robot 0's uniform candidates plus its own previous optima and jitter."""
    model = _model(survival_metric=None)
    cfg = SearchConfig(n_samples=96, n_previous=4, n_jitter=2, shared_candidates=True, score_chunk=32)
    n = 3
    beliefs = jax.vmap(_belief)(jax.random.split(jax.random.PRNGKey(10), n))
    prev = jax.random.uniform(jax.random.PRNGKey(11), (n, 4, G))
    prev_ok = jnp.asarray([[True, False, True, False]] * n)
    keys = jax.random.split(jax.random.PRNGKey(12), n)
    run = jax.vmap(lambda b, p, ok, k: search(model, b, jnp.zeros(0), jnp.zeros(0), p, ok, 0.5, k, cfg)[0])
    gains = run(beliefs, prev, prev_ok, keys)
    unshared = dataclasses.replace(cfg, shared_candidates=False)
    first_uniform = candidates(keys[0], G, prev[0], prev_ok[0], unshared)[0][:96]
    for i in range(n):
        own, valid = candidates(keys[i], G, prev[i], prev_ok[i], unshared)
        pts = jnp.concatenate([first_uniform, own[96:]])
        belief = jax.tree.map(lambda x: x[i], beliefs)
        np.testing.assert_allclose(gains[i], _brute_force(model, belief, pts, valid, 0.5), atol=1e-6)
        # one robot alone: sharing changes nothing
        alone = search(model, belief, jnp.zeros(0), jnp.zeros(0), prev[i], prev_ok[i], 0.5, keys[i], cfg)[0]
        np.testing.assert_allclose(alone, _brute_force(model, belief, own, valid, 0.5), atol=1e-6)


def test_scoring_in_blocks_matches_scoring_at_once():
    model, belief = _model(), _belief(jax.random.PRNGKey(13))
    prev, prev_ok = jax.random.uniform(jax.random.PRNGKey(14), (4, G)), jnp.ones(4, bool)
    outs = [search(model, belief, jnp.zeros(0), jnp.zeros(0), prev, prev_ok, 0.5, jax.random.PRNGKey(15),
                   SearchConfig(n_samples=100, n_previous=4, survival_weight=1.0, score_chunk=c)) for c in (0, 16)]
    np.testing.assert_allclose(outs[0][0], outs[1][0], atol=1e-6)
    for a, b in zip(outs[0][1][:5], outs[1][1][:5]):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_shared_candidates_exclude_the_safe_set():
    with pytest.raises(ValueError, match="safe set"):
        SearchConfig(shared_candidates=True, trust_radius=0.5)


class KnownImprovement:
    """A toy model with known posterior: reward y0 = w0 g0 + w1 (w1 an offset every gain shares) and
    survival y1 = w2 (every gain survives)."""

    def __init__(self):
        from types import SimpleNamespace

        self.config = SimpleNamespace(gain_dim=2, n_metrics=2, n_bases=3, cost_weights=(1.0, 0.0), survival_metric=1)
        self.scalers = SimpleNamespace(metric_mean=jnp.zeros(2), metric_std=jnp.ones(2))

    def phi_unit(self, g, task, latent):
        phi = jnp.zeros(g.shape[:1] + (3, 2))
        return phi.at[:, 0, 0].set(g[:, 0]).at[:, 1, 0].set(1.0).at[:, 2, 1].set(1.0)


@jax.jit
def _jit_improvement_search(hyper, previous_safe, key, belief):
    prev = jnp.zeros((32, 2)).at[:2].set(jnp.asarray([[0.6, 0.5], [0.2, 0.5]]))
    valid = jnp.arange(32) < 2
    safe = valid & previous_safe
    g, info = search(KnownImprovement(), belief, jnp.zeros(0), jnp.zeros(0), prev, valid, 0.0, key, _SIZES, hyper,
                     safe_anchors=prev, safe_ok=safe, previous_safe=safe)
    pts, ok = candidates(key, 2, prev, valid, _SIZES, prev, safe, 1.0)  # the same candidates
    return g, info, jnp.max(jnp.where(ok, pts[:, 0], -1.0))


def test_improvement_constraint_on_a_known_posterior():
    """Gains beat the incumbent g_inc with posterior probability P((g0 - g_inc) w0 > 0); w0 ~ N(1, 0.1^2), so
    every gain above the incumbent qualifies iff kappa * 0.1 < 1.  The shared offset w1 (std 10) cancels in
    the difference.  Otherwise the incumbent (the known-safe gains with the best posterior mean) is run."""
    belief = Belief(jnp.asarray([1.0, 0.0, 1.0]), jnp.diag(jnp.asarray([0.01, 100.0, 0.0])))
    both, second = jnp.asarray([True, True] + [False] * 30), jnp.asarray([False, True] + [False] * 30)

    def run(kappa, safe, key=0):
        h = dataclasses.replace(_SIZES, improve_kappa=kappa).hyper()
        return _jit_improvement_search(h, safe, jax.random.PRNGKey(key), belief)

    for key in range(2):
        g, info, top = run(5.0, both, key)  # kappa sigma = 0.5: the best candidate qualifies
        np.testing.assert_allclose(g[0], top, atol=1e-6)
        assert not bool(info.fallback) and float(top) > 0.6
        g, info, _ = run(-np.inf, both, key)  # off
        np.testing.assert_allclose(g[0], top, atol=1e-6)
    g, info, _ = run(20.0, both)  # kappa sigma = 2: no gain is better with that confidence -> the incumbent
    np.testing.assert_allclose(g, [0.6, 0.5])
    assert bool(info.fallback)
    g, info, _ = run(20.0, second)  # 0.6 crashed: the incumbent is 0.2, although 0.6 is predicted better
    np.testing.assert_allclose(g, [0.2, 0.5])
    assert bool(info.fallback)
    g, info, top = run(20.0, jnp.zeros(32, bool))  # nothing known safe: the constraint is inactive
    np.testing.assert_allclose(g[0], top, atol=1e-6)
    assert not bool(info.fallback)


def test_improve_kappa_is_checked():
    with pytest.raises(ValueError, match="improve_kappa"):
        SearchConfig(improve_kappa=float("nan"))
    assert SearchConfig(improve_kappa=1.0).safe_mode and not SearchConfig(improve_kappa=1.0).paper().safe_mode


def test_near_best_keeps_the_known_gains_within_the_margin_of_the_best_measured():
    measured = jnp.asarray([1.0, 3.0, 2.5, 5.0, 2.9])
    known = jnp.asarray([True, True, True, False, True])  # index 3 (the highest) crashed
    np.testing.assert_array_equal(near_best(measured, known, 0.0), [False, True, False, False, False])
    np.testing.assert_array_equal(near_best(measured, known, 0.2), [False, True, False, False, True])
    np.testing.assert_array_equal(near_best(measured, known, jnp.inf), known)
    valid = jnp.asarray([True, True, True, True, False])
    cand, centres = best_centred(valid, known, measured, 0.0)
    np.testing.assert_array_equal(cand, [False, True, False, False, False])
    np.testing.assert_array_equal(centres, cand)
    cand, centres = best_centred(valid, known, measured, jnp.inf)  # off: unchanged
    np.testing.assert_array_equal(cand, valid)
    np.testing.assert_array_equal(centres, known)
    cand, centres = best_centred(valid, jnp.zeros(5, bool), measured, 0.0)  # nothing survived: unchanged
    np.testing.assert_array_equal(cand, valid)


def _walk(best_margin, n_trials=12, radius=0.05):
    """The toy model predicts reward g0 (higher is always better); the robot measures -(g0 - 0.3)^2, best at the
    start g0 = 0.3.  Returns the gains run and their measured rewards."""
    hyper = dataclasses.replace(_SIZES, trust_radius=radius, best_margin=best_margin).hyper()
    belief = Belief(jnp.ones(2), jnp.zeros((2, 2)))
    run = [jnp.asarray([0.3, 0.5])]
    for k in range(n_trials):
        prev = jnp.zeros((32, 2)).at[:len(run)].set(jnp.stack(run))
        ran = jnp.arange(32) < len(run)  # every gain run survived
        measured = jnp.zeros(32).at[:len(run)].set(-(jnp.stack(run)[:, 0] - 0.3) ** 2)
        valid, centres = best_centred(ran, ran, measured, hyper.best_margin)
        g, _ = _jit_known_search(hyper, prev, valid, ran, jax.random.PRNGKey(k), belief, prev, centres)
        run.append(g)
    return np.asarray(jnp.stack(run))


def test_best_measured_centre_stops_a_walk_that_the_model_keeps_predicting_better():
    """Without the best-measured centre the safe set grows from every gain run, so the search walks g0 up by up
    to the radius per trial although each step measures worse; with it every proposal stays within the radius
    of the best measured gains (the start)."""
    free = _walk(jnp.inf)
    assert free[-1, 0] > 0.3 + 4 * 0.05
    centred = _walk(0.0)
    assert np.all(np.abs(centred - centred[0]).max(-1) <= 0.05 + 1e-6)
    assert centred[1:, 0].min() > 0.3  # it still tries the direction the model prefers


def test_best_margin_is_part_of_the_safe_mode():
    cfg = SearchConfig(trust_radius=0.05, best_margin=0.0)
    assert cfg.safe_mode and not cfg.paper().safe_mode and cfg.paper().best_margin == float("inf")
    assert SearchConfig(best_margin=0.0).safe_mode
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="best_margin"):
            SearchConfig(best_margin=bad)


def test_the_best_measured_centre_in_the_evaluation_loop():
    """Toy robot: error (g - 0.5)^2, never crashes.  With ``best_margin = 0`` every proposal after the warm start
    lies within the trust radius of the warm-start gains or of the gains with the lowest error measured before it."""
    import dataclasses as dc

    from occam_jax import adapters
    from occam_jax.evaluate import evaluate
    from occam_jax.model import init_model
    from toys import SCALERS, SYSTEM, CountingSystem

    @dc.dataclass(frozen=True)
    class Bowl(CountingSystem):
        def run_segment(self, params, gains, task, state, key):
            return super().run_segment(params, gains, task, state, key)._replace(crashed=jnp.asarray(False))

    system = Bowl(**{f.name: getattr(SYSTEM, f.name) for f in dc.fields(SYSTEM)})
    cfg = ModelConfig.for_system(system, hidden=(8,), n_bases=3, encoder_hidden=(4,), latent_dim=2)
    model = init_model(cfg, SCALERS, jax.random.PRNGKey(0))
    radius = 0.08
    search_cfg = SearchConfig(n_samples=64, n_previous=16, n_jitter=0, beta0=2.0, trust_radius=radius, best_margin=0.0)
    ad = adapters.occam(model, search_cfg, first_gains=jnp.asarray([0.2]))
    ep = evaluate(system, ad, np.full((4, 1), 0.5, np.float32), jnp.zeros((4, 0)), [0, 1], 12, progress=False)
    g = np.asarray(ep.gains[..., 0]).reshape(-1, 12)  # (runs, T)
    assert not np.asarray(ep.crashed).any()
    for run in g:
        for t in range(1, len(run)):
            best = run[:t][np.argmin((run[:t] - 0.5) ** 2)]
            assert min(abs(run[t] - best), abs(run[t] - 0.2)) <= radius + 1e-6


def test_traced_safe_mode_matches_the_config():
    for cfg in (SearchConfig(), SearchConfig(min_survival=0.5), SearchConfig(trust_radius=0.2),
                SearchConfig(improve_kappa=0.0), SearchConfig(survival_drop=0.0), SearchConfig(best_margin=0.0),
                SearchConfig(trust_radius=0.1, best_margin=0.0, improve_kappa=1.0).paper()):
        assert bool(cfg.hyper().safe_mode) == cfg.safe_mode
