"""Randomised Branin and Hartmann-6 benchmark families (supp. section 2.1, Tables 5-6).

The "gains" are the function inputs x, the single metric is f(x), and the reward is
J = -f (lower is better).  There is no history and no task, so the context is empty and a
"segment" is one function evaluation.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from occam_jax.system import Box, ParamSpace, Segment, System, named

# ---------------------------------------------------------------------------------------
# Branin: f(x) = a (x2 - b x1^2 + c x1 - r)^2 + s (1 - t) cos(x1) + s,  theta = [a,b,c,r,s,t]
class BraninParams(NamedTuple):
    a: float
    b: float
    c: float
    r: float
    s: float
    t: float


BRANIN_NOMINAL = (1.0, 5.1 / (4 * np.pi**2), 5.0 / np.pi, 6.0, 10.0, 1.0 / (8 * np.pi))
BRANIN_MINIMISERS = ((-np.pi, 12.275), (np.pi, 2.275), (9.42478, 2.475))
BRANIN_MINIMUM = 0.397887


def branin(x, theta):
    """Branin function. x: (..., 2), theta: (..., 6) = [a, b, c, r, s, t] -> (...)."""
    p = named(BraninParams, theta)
    x1, x2 = x[..., 0], x[..., 1]
    return p.a * (x2 - p.b * x1**2 + p.c * x1 - p.r) ** 2 + p.s * (1 - p.t) * jnp.cos(x1) + p.s


# ---------------------------------------------------------------------------------------
# Hartmann-6: four Gaussian bumps with weights alpha = theta.
class HartmannParams(NamedTuple):
    alpha1: float
    alpha2: float
    alpha3: float
    alpha4: float


HARTMANN_A = np.array(
    [[10, 3, 17, 3.5, 1.7, 8], [0.05, 10, 17, 0.1, 8, 14], [3, 3.5, 1.7, 10, 17, 8], [17, 8, 0.05, 10, 0.1, 14]],
    np.float32,
)
HARTMANN_P = 1e-4 * np.array(
    [
        [1312, 1696, 5569, 124, 8283, 5886],
        [2329, 4135, 8307, 3736, 1004, 9991],
        [2348, 1451, 3522, 2883, 3047, 6650],
        [4047, 8828, 8732, 5743, 1091, 381],
    ],
    np.float32,
)
HARTMANN_NOMINAL = (1.0, 1.2, 3.0, 3.2)
HARTMANN_MINIMISER = (0.20169, 0.150011, 0.476874, 0.275332, 0.311652, 0.6573)
HARTMANN_MINIMUM = -3.32237
# The original code's normalisation constant for its positive, minimised form.
HARTMANN_POSITIVE_SCALE = 3.322368011391339


def hartmann_bumps(x, theta):
    """sum_i theta_i exp(-sum_j A_ij (x_j - P_ij)^2).  x: (..., 6), theta: (..., 4) -> (...)."""
    d = x[..., None, :] - HARTMANN_P  # (..., 4, 6)
    inner = jnp.sum(HARTMANN_A * d**2, axis=-1)  # (..., 4)
    return jnp.sum(theta * jnp.exp(-inner), axis=-1)


def hartmann(x, theta, form: str = "positive"):
    """Hartmann-6.  ``form="signed"``: textbook -sum (minimum -3.32237 at nominal theta).
    ``form="positive"``: +sum / 3.322368, the form the paper's Table 10 was computed with."""
    bumps = hartmann_bumps(x, theta)
    if form == "signed":
        return -bumps
    if form == "positive":
        return bumps / HARTMANN_POSITIVE_SCALE
    raise ValueError(f"unknown Hartmann form {form!r}; use 'positive' or 'signed'")


# ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class BenchmarkSystem(System):
    """An analytic function as a System: one segment = one evaluation, no context."""

    function: str = "branin"
    hartmann_form: str = "positive"

    def init_state(self, params, task, key):
        del params, task, key
        return jnp.zeros((0,), jnp.float32)

    def evaluate(self, gains, params):
        """f(gains; params) for gains (..., G) and params (..., P)."""
        if self.function == "branin":
            return branin(gains, params)
        return hartmann(gains, params, self.hartmann_form)

    def run_segment(self, params, gains, task, state, key):
        del task, key
        f = self.evaluate(gains, params)[..., None]
        return Segment(metrics=f, context=self.empty_context(), state=state, crashed=jnp.zeros((), bool))


def make_branin() -> BenchmarkSystem:
    return BenchmarkSystem(
        name="branin",
        function="branin",
        params=ParamSpace(
            names=BraninParams._fields,
            train=Box((0.8, 0.11, 1.2, 5.5, 9.0, 0.035), (1.2, 0.13, 1.8, 6.5, 11.0, 0.045)),
            full=Box((0.5, 0.1, 1.0, 5.0, 8.0, 0.03), (1.5, 0.15, 2.0, 7.0, 12.0, 0.05)),
        ),
        gain_names=("x1", "x2"),
        gains=Box((-5.0, 0.0), (10.0, 15.0)),
        nominal_gains=(2.5, 7.5),  # centre of the box: there is no "nominal controller"
        metric_names=("f",),
        invert_metrics=(False,),
        cost_weights=(-1.0,),  # J = -f
        ood_joint_side=True,  # the original test set: all parameters low together or all high
    )


def make_hartmann(form: str = "positive") -> BenchmarkSystem:
    if form not in ("positive", "signed"):
        raise ValueError(f"unknown Hartmann form {form!r}; use 'positive' or 'signed'")
    return BenchmarkSystem(
        name="hartmann",
        function="hartmann",
        hartmann_form=form,
        params=ParamSpace(
            names=HartmannParams._fields,
            train=Box((1.0, 1.0, 2.4, 3.0), (1.5, 1.2, 3.0, 3.4)),
            full=Box((0.5, 0.6, 2.0, 2.8), (1.5, 1.4, 3.0, 3.6)),
        ),
        gain_names=tuple(f"x{i + 1}" for i in range(6)),
        gains=Box((0.0,) * 6, (1.0,) * 6),
        nominal_gains=(0.5,) * 6,
        metric_names=("f",),
        invert_metrics=(False,),
        cost_weights=(-1.0,),
    )
