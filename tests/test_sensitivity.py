"""The safe-mode selection rule and the schedule helper of the sensitivity grids."""
from experiments.configs import linear_beta
from experiments.sensitivity import SAFE_GRID, choose_safe
from occam_jax.search import SearchConfig


def test_choose_safe_takes_the_best_reward_within_nominals_crash_rate_plus_two_points():
    nominal = dict(reward=0.5, crash=10.0)
    stats = [dict(reward=2.0, crash=12.5), dict(reward=0.9, crash=12.0), dict(reward=0.7, crash=3.0)]
    assert choose_safe(stats, nominal) == 1  # 12.5 % is over the margin, 12.0 % is inside it
    # none within the margin: the lowest crash rate, ties broken by the reward
    stats = [dict(reward=2.0, crash=30.0), dict(reward=0.4, crash=20.0), dict(reward=0.6, crash=20.0)]
    assert choose_safe(stats, nominal) == 2


def test_linear_beta_reaches_beta_last_at_the_last_trial():
    for n in (1, 2, 20, 100):
        s = SearchConfig(**linear_beta(1.0, -0.5, n))
        assert s.beta0 == 1.0 and abs(s.beta0 + (n - 1) * s.beta_step - (-0.5 if n > 1 else 1.0)) < 1e-12


def test_every_safe_grid_setting_is_a_valid_search_and_labels_are_unique():
    labels = [label for label, _, _ in SAFE_GRID]
    assert len(set(labels)) == len(labels)
    for label, over, warm in SAFE_GRID:
        s = SearchConfig(**over)
        assert s.safe_mode == (label != "paper (safe mode off)" and not label.startswith("w_s")), label
        assert warm in (None, True, False)


def test_several_training_seeds_pool_their_runs_and_report_each_seeds_reward():
    """Two 'models' run fixed gains 0.5 and 0.3 on toy robots without crashes: each seed's final reward
    equals that of its own evaluation, and the pooled numbers cover the runs of both."""
    import dataclasses

    import jax.numpy as jnp
    import numpy as np

    from experiments.report import pool
    from experiments.sensitivity import evaluate_models, per_seed_rewards, robot_stats
    from occam_jax.adapters import NominalAdapter
    from occam_jax.evaluate import evaluate
    from tests.toys import SYSTEM

    system = dataclasses.replace(SYSTEM, crash_at=99)
    params, tasks = np.asarray([[0.45], [0.55]]), jnp.zeros((2, 0))
    eps = evaluate_models(system, [0.5, 0.3], lambda g: NominalAdapter(jnp.asarray([g])), params, tasks, [0, 1], 4)
    assert len(eps) == 2 and pool(eps).launched.shape == (4, 2)
    alone = [robot_stats(evaluate(system, NominalAdapter(jnp.asarray([g])), params, tasks, [0, 1], 4,
                                  progress=False), 2)["reward"] for g in (0.5, 0.3)]
    np.testing.assert_allclose(per_seed_rewards(eps, 2), alone, rtol=1e-6)
    assert alone[0] > alone[1]  # 0.5 is the closer to both robots' theta
    st = robot_stats(pool(eps), 2)
    assert st["runs"] == 8 and st["crash"] == 0.0
    np.testing.assert_allclose(st["reward"], np.mean(alone), rtol=1e-6)
