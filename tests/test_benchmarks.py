"""Branin and Hartmann against their textbook optima; the out-of-distribution sampler."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import get_system
from sims.benchmarks import (BRANIN_MINIMISERS, BRANIN_MINIMUM, BRANIN_NOMINAL, HARTMANN_MINIMISER, HARTMANN_MINIMUM,
                             HARTMANN_NOMINAL, branin, hartmann)


def test_branin_textbook_minimum_at_its_three_minimisers():
    theta = jnp.asarray(BRANIN_NOMINAL)
    for x in BRANIN_MINIMISERS:
        assert float(branin(jnp.asarray(x), theta)) == pytest.approx(BRANIN_MINIMUM, abs=1e-4)
    # and nothing in a dense grid of the box goes lower
    g = jnp.stack(jnp.meshgrid(jnp.linspace(-5, 10, 601), jnp.linspace(0, 15, 601)), -1).reshape(-1, 2)
    assert float(branin(g, theta).min()) >= BRANIN_MINIMUM - 1e-3


def test_hartmann_signed_textbook_minimum():
    theta = jnp.asarray(HARTMANN_NOMINAL)
    assert float(hartmann(jnp.asarray(HARTMANN_MINIMISER), theta, "signed")) == pytest.approx(HARTMANN_MINIMUM, abs=1e-4)
    x = jax.random.uniform(jax.random.PRNGKey(0), (100_000, 6))
    assert float(hartmann(x, theta, "signed").min()) > HARTMANN_MINIMUM


def test_hartmann_positive_form_is_the_original_normalised_sum():
    x = jax.random.uniform(jax.random.PRNGKey(1), (50, 6))
    theta = jnp.asarray(HARTMANN_NOMINAL)
    np.testing.assert_allclose(hartmann(x, theta, "positive"), -hartmann(x, theta, "signed") / 3.322368011391339,
                               rtol=1e-6)
    # its maximum at the nominal theta is 1 at the textbook minimiser
    assert float(hartmann(jnp.asarray(HARTMANN_MINIMISER), theta, "positive")) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("name", ["branin", "hartmann"])
def test_system_segment_evaluates_the_function(name):
    s = get_system(name) if name == "branin" else get_system(name, form="signed")
    nominal = jnp.asarray(BRANIN_NOMINAL if name == "branin" else HARTMANN_NOMINAL)
    x = jnp.asarray(BRANIN_MINIMISERS[1] if name == "branin" else HARTMANN_MINIMISER)
    seg = s.run_segment(nominal, x, s.sample_task(jax.random.PRNGKey(0)), s.init_state(nominal, None, None), None)
    want = BRANIN_MINIMUM if name == "branin" else HARTMANN_MINIMUM
    assert float(seg.metrics[0]) == pytest.approx(want, abs=1e-4)
    assert not bool(seg.crashed)


@pytest.mark.parametrize("name", ["branin", "hartmann"])
def test_ood_sampler_is_outside_the_train_box_on_every_dimension(name):
    s = get_system(name)
    p = np.asarray(s.params.sample_ood(jax.random.PRNGKey(3), (2000,), joint_side=s.ood_joint_side))
    lo, hi = np.asarray(s.params.train.low), np.asarray(s.params.train.high)
    assert np.all((p < lo) | (p > hi)), "some dimension fell inside the training box"
    assert np.all(s.params.full.contains(p))
    if s.ood_joint_side:  # Branin: all low together or all high together
        side = p > hi
        assert np.all(side.all(1) | (~side).all(1))


def test_param_space_check_rejects_bad_vectors():
    s = get_system("branin")
    with pytest.raises(ValueError, match="expected last axis 6"):
        s.params.check(np.ones(5))
    with pytest.raises(ValueError, match="outside the full box"):
        s.params.check(np.asarray(BRANIN_NOMINAL) * 10)
    with pytest.raises(ValueError, match="NaN"):
        s.params.check(np.full(6, np.nan))


def test_unknown_system_name():
    with pytest.raises(ValueError, match="unknown system 'rocket'"):
        get_system("rocket")
