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
