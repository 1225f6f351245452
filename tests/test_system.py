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


def test_edge_draws_lie_in_the_outer_fraction_of_every_training_range_on_both_sides():
    from occam_jax.system import Box, ParamSpace

    space = ParamSpace(("a", "b"), train=Box((1.0, -2.0), (3.0, 2.0)), full=Box((0.0, -4.0), (4.0, 4.0)))
    p = np.asarray(space.sample_edge(jax.random.PRNGKey(0), (4000,), fraction=0.1))
    lo, hi = np.array([1.0, -2.0]), np.array([3.0, 2.0])
    depth = np.minimum(p - lo, hi - p) / (hi - lo)  # distance to the nearer face, in range units
    assert space.train.contains(p).all()
    assert depth.max() <= 0.1 + 1e-6
    near_upper = (hi - p) < (p - lo)
    assert 0.45 < near_upper.mean() < 0.55  # both faces of every dimension
    assert abs(depth.mean() - 0.05) < 0.005  # uniform in the outer tenth
    with np.testing.assert_raises(ValueError):
        space.sample_edge(jax.random.PRNGKey(0), (2,), fraction=0.7)


def test_kept_fields_leave_out_a_later_field_only_while_it_holds_its_default():
    """A field added later (dataclass metadata ``added_later``, a NamedTuple's ``_later_fields``) is left
    out at its default and kept at any other value; other fields are always kept."""
    from typing import NamedTuple

    from occam_jax.system import kept_fields

    @dataclasses.dataclass(frozen=True)
    class Options:
        a: int = 1
        b: float = dataclasses.field(default=0.0, metadata={"added_later": True})
        c: object = dataclasses.field(default=None, metadata={"added_later": True})

    class Record(NamedTuple):
        x: float = 2.0
        y: float = 0.0
        _later_fields = ("y",)

    assert kept_fields(Options()) == {"a": 1}
    assert kept_fields(Options(a=1, b=0.5, c="on")) == {"a": 1, "b": 0.5, "c": "on"}
    assert kept_fields(Record()) == {"x": 2.0} and kept_fields(Record(2.0, 1.0)) == {"x": 2.0, "y": 1.0}
    assert kept_fields(Record(0.0, 0.0)) == {"x": 0.0}  # x is not a later field: kept at any value
    assert kept_fields(Record(2.0, 0)) == {"x": 2.0}  # an int equal to the float default is the default
    assert set(kept_fields(Options(b=np.zeros(3)))) == {"a", "b"}  # an array has no single truth value: kept
