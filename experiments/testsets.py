"""Out-of-distribution test sets: (params (R, P), tasks pytree with leading axis R).

Benchmarks: ``n_test`` vectors with every dimension outside the training box.  Robots follow
the original test sets' recipe (facts file section 6): half of the parameter vectors with all
dimensions on the same side of the training box, half with each dimension's side drawn
independently, crossed with a few fixed tasks.
"""
from __future__ import annotations

import jax
import numpy as np

# A Hummingbird-class vehicle (the original's last quadrotor test row): far outside even the
# full box, 5x the Crazyflie's mass.
HUMMINGBIRD = (0.15, 3.65e-3, 3.68e-3, 7e-3, 2e-6)


def ood_params(system, n: int, key, half_joint: bool = True) -> np.ndarray:
    """``n`` vectors outside the training box on every dimension; with ``half_joint`` the first
    half take one side for all dimensions together (the original's ``half=i<8``)."""
    k1, k2 = jax.random.split(key)
    if not half_joint:
        return np.asarray(system.params.sample_ood(k1, (n,), joint_side=system.ood_joint_side))
    n_joint = n // 2
    joint = system.params.sample_ood(k1, (n_joint,), joint_side=True)
    free = system.params.sample_ood(k2, (n - n_joint,), joint_side=False)
    return np.concatenate([np.asarray(joint), np.asarray(free)])


def cross(params: np.ndarray, tasks):
    """Every parameter vector with every task: params (R*N, P), tasks with leading axis R*N."""
    n_p = params.shape[0]
    n_t = jax.tree.leaves(tasks)[0].shape[0]
    p = np.repeat(params, n_t, axis=0)
    t = jax.tree.map(lambda x: np.tile(np.asarray(x), (n_p,) + (1,) * (np.ndim(x) - 1)), tasks)
    return p, t


def build(cfg, system):
    """The test set of ``cfg`` for ``system``."""
    key = jax.random.PRNGKey(cfg.test_seed)
    k_p, k_t = jax.random.split(key)
    if system.name in ("branin", "hartmann"):
        params = np.asarray(system.params.sample_ood(k_p, (cfg.n_test,), joint_side=system.ood_joint_side))
        tasks = jax.vmap(system.sample_task)(jax.random.split(k_t, cfg.n_test))
        return params, tasks
    if system.name == "quadrotor":
        from sims.quadrotor import fixed_test_tasks

        params = ood_params(system, cfg.n_test - 1, k_p)
        params = np.concatenate([params, np.asarray([HUMMINGBIRD], np.float32)])
        return cross(params, fixed_test_tasks())
    if system.name == "racecar":
        from sims.racecar import TEST_TRACK_SEEDS

        return cross(ood_params(system, cfg.n_test, k_p), system.tasks(list(TEST_TRACK_SEEDS)))
    if system.name == "quadruped":
        from sims.quadruped import fixed_test_tasks

        return cross(ood_params(system, cfg.n_test, k_p), fixed_test_tasks())
    params = ood_params(system, cfg.n_test, k_p)
    tasks = jax.vmap(system.sample_task)(jax.random.split(k_t, cfg.n_test))
    return params, tasks

