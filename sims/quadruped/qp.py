"""A fixed-iteration box-constrained QP solver in pure JAX (jit- and vmap-friendly).

    minimise  1/2 x^T H x + g^T x   subject to  lo <= x <= hi     (H symmetric positive semidefinite)

Method: accelerated projected gradient (FISTA) with Jacobi (diagonal) preconditioning, a
Gershgorin bound on the largest eigenvalue of the preconditioned Hessian as the step size (so it
never diverges) and O'Donoghue-Candes gradient restarts.  ``H`` is only touched through a
mat-vec, so a structured Hessian (the model-predictive controller's) never has to be formed.
Fixed iteration count: the same program for every robot in a batch, no data-dependent loops.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp


class QPResult(NamedTuple):
    x: jax.Array  # (..., n) solution estimate
    kkt: jax.Array  # () natural (projected-gradient) residual ||x - clip(x - grad, lo, hi)||_inf


def solve_box_qp(matvec: Callable, g, lo, hi, diag, row_bound, x0=None, iters: int = 100) -> QPResult:
    """Solve the box QP with ``iters`` preconditioned FISTA steps.

    matvec: x (n,) -> H x; g, lo, hi, diag (n,): linear term, bounds (+-inf allowed), diag(H) > 0;
    row_bound (n,): an upper bound on the row sums of |D H D| with D = diag^(-1/2) (see
    :func:`gershgorin_rows`), giving the step size 1 / max(row_bound); x0: warm start (clipped
    into the box).  Returns QPResult(x, kkt residual).
    """
    g = jnp.asarray(g)
    n = g.shape[-1]
    lo = jnp.broadcast_to(jnp.asarray(lo, g.dtype), (n,))
    hi = jnp.broadcast_to(jnp.asarray(hi, g.dtype), (n,))
    d = jnp.maximum(jnp.asarray(diag, g.dtype), 1e-12)
    step = 1.0 / (d * jnp.max(row_bound))  # preconditioned step: D^2 / L
    x = jnp.zeros((n,), g.dtype) if x0 is None else jnp.asarray(x0, g.dtype)
    x = jnp.clip(x, lo, hi)

    def body(carry, _):
        x, y, t = carry
        x_new = jnp.clip(y - step * (matvec(y) + g), lo, hi)
        t_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
        restart = jnp.vdot(y - x_new, x_new - x) > 0.0  # momentum points uphill: drop it
        t_new = jnp.where(restart, 1.0, t_new)
        y_new = jnp.where(restart, x_new, x_new + ((t - 1.0) / t_new) * (x_new - x))
        return (x_new, y_new, t_new), None

    (x, _, _), _ = jax.lax.scan(body, (x, x, jnp.ones((), g.dtype)), None, length=iters)
    return QPResult(x=x, kkt=kkt_residual(matvec(x) + g, x, lo, hi))


def kkt_residual(grad, x, lo, hi):
    """Natural residual of the box-QP optimality conditions: 0 exactly at the optimum."""
    return jnp.max(jnp.abs(x - jnp.clip(x - grad, lo, hi)))


def gershgorin_rows(H, diag=None):
    """Row sums of |D H D| (D = diag(H)^(-1/2)) for an explicit (n, n) H: an upper bound on the
    largest eigenvalue of the preconditioned Hessian."""
    d = jnp.diag(H) if diag is None else diag
    s = 1.0 / jnp.sqrt(jnp.maximum(d, 1e-12))
    return s * (jnp.abs(H) @ s)


def solve_dense(H, g, lo, hi, x0=None, iters: int = 200) -> QPResult:
    """:func:`solve_box_qp` for an explicit dense (n, n) Hessian."""
    H = jnp.asarray(H)
    return solve_box_qp(lambda v: H @ v, g, lo, hi, jnp.diag(H), gershgorin_rows(H), x0=x0, iters=iters)
