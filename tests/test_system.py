"""The System base class: the survival metric comes from Segment.crashed."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.system import Context, System


@dataclasses.dataclass(frozen=True)
class Robot(System):
    metric_names: tuple = ("error", "survived", "effort")
    survival_metric: int | None = 1


def test_the_survival_metric_is_one_minus_crashed_at_its_index():
    robot, ctx = Robot(), Context(history=jnp.zeros((0, 0)), task=jnp.zeros((0,)))
    measured = jnp.asarray([[0.5, 2.0], [0.75, 3.0], [0.25, 4.0]])
    crashed = jnp.asarray([False, True, False])
    seg = jax.vmap(lambda m, c: robot.make_segment(m, ctx, 0, c))(measured, crashed)
    np.testing.assert_array_equal(np.asarray(seg.metrics), [[0.5, 1.0, 2.0], [0.75, 0.0, 3.0], [0.25, 1.0, 4.0]])
    np.testing.assert_array_equal(np.asarray(seg.crashed), [False, True, False])
    assert robot.is_robot


def test_a_system_without_a_survival_metric_keeps_its_metrics():
    plain = dataclasses.replace(Robot(), metric_names=("error", "effort"), survival_metric=None)
    seg = plain.make_segment(jnp.asarray([0.5, 2.0]), None, 0, True)
    np.testing.assert_array_equal(np.asarray(seg.metrics), [0.5, 2.0])
    assert bool(seg.crashed) and not plain.is_robot
