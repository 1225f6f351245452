"""The safe-mode selection rule and the schedule helper of the sensitivity grids."""
from experiments.configs import linear_beta
from experiments.sensitivity import SAFE_GRID, choose_safe, crash_excess
from occam_jax.search import SearchConfig


def _runs(crashes: int, first: bool = True, n: int = 400):
    """A stats entry's per-run crash flags: ``crashes`` of ``n`` runs crashed, the first or the last ones."""
    import numpy as np
    c = np.zeros(n, bool)
    c[slice(0, crashes) if first else slice(n - crashes, n)] = True
    return c


def test_choose_safe_takes_the_best_reward_whose_paired_crash_excess_bound_is_within_two_points():
    nominal = dict(reward=0.5, crashed_runs=_runs(40))  # 10 % of 400 runs
    # 12 more robots crash: excess 3 points -> out; 40 other robots crash instead of Nominal's: excess 0
    # but 80 discordant pairs give an SE of 2.24 points -> out, although its crash rate equals Nominal's;
    # 4 more robots crash: excess 1 point, SE 0.5 -> bound 1.5, eligible
    stats = [dict(reward=2.0, crashed_runs=_runs(52)), dict(reward=1.5, crashed_runs=_runs(40, first=False)),
             dict(reward=0.9, crashed_runs=_runs(44)), dict(reward=0.7, crashed_runs=_runs(12))]
    assert choose_safe(stats, nominal) == 2
    assert choose_safe(stats, nominal, z=0.0) == 1  # without the noise allowance the discordant one qualifies
    # none within the margin: the lowest bound, ties broken by the reward
    stats = [dict(reward=2.0, crashed_runs=_runs(160)), dict(reward=0.4, crashed_runs=_runs(120)),
             dict(reward=0.6, crashed_runs=_runs(120))]
    assert choose_safe(stats, nominal) == 2


def test_crash_excess_pairs_every_training_seed_with_nominals_runs():
    import numpy as np
    nominal = dict(crashed_runs=np.array([1, 0, 0, 0], bool))
    st = dict(crashed_runs=np.array([1, 1, 0, 0, 0, 0, 0, 0], bool))  # two seeds: seed 0 adds robot 1
    excess, se = crash_excess(st, nominal)
    d = np.array([0, 1, 0, 0, -1, 0, 0, 0], float)
    assert np.isclose(excess, 0.0) and np.isclose(se, 100 * d.std(ddof=1) / np.sqrt(8))
    import pytest
    with pytest.raises(ValueError, match="pair"):
        crash_excess(dict(crashed_runs=np.zeros(6, bool)), nominal)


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


def test_validation_vehicles_keep_those_the_nominal_gains_launch_or_fly_throughout():
    """A toy robot crashes its initial segment when theta > 0.55 and a later one when theta > 0.5:
    'initial' keeps exactly theta <= 0.55, 'whole' exactly theta <= 0.5, and the kept Nominal runs match."""
    import dataclasses

    import jax.numpy as jnp
    import numpy as np
    import pytest

    from experiments.configs import get_config
    from experiments.sensitivity import validation_draw, validation_vehicles
    from tests.toys import CountingSystem, SYSTEM

    @dataclasses.dataclass(frozen=True)
    class ThresholdCrash(CountingSystem):
        def run_segment(self, params, gains, task, state, key):
            seg = super().run_segment(params, gains, task, state, key)
            return seg._replace(crashed=jnp.where(state == 0, params[0] > 0.55, (state == 2) & (params[0] > 0.5)))

    system = ThresholdCrash(**{f.name: getattr(SYSTEM, f.name) for f in dataclasses.fields(SYSTEM)})
    cfg = get_config("branin").scaled(n_trials=5)
    theta = validation_draw(system, 40)[0][:, 0]
    assert (theta > 0.55).any() and ((theta > 0.5) & (theta <= 0.55)).any() and (theta <= 0.5).any()
    for rule, limit in (("initial", 0.55), ("whole", 0.5)):
        params, _, ep = validation_vehicles(system, cfg, [0, 1], 40, keep_rule=rule)
        np.testing.assert_array_equal(params[:, 0], theta[theta <= limit])
        assert np.asarray(ep.launched).all()
        assert np.asarray(ep.crashed).any(-1).any(-1).tolist() == (params[:, 0] > 0.5).tolist()
    with pytest.raises(ValueError, match="keep_rule"):
        validation_vehicles(system, cfg, [0], 4, keep_rule="most")
