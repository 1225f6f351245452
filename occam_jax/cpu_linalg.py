"""Batched linear algebra on several CPU devices without jaxlib 0.10's LAPACK deadlock.

jaxlib < 0.11 runs a batched LAPACK or BLAS call on the CPU (Cholesky, triangular solve, LU) by
splitting the batch over XLA's intra-op thread pool and blocking until the pieces are done. That
pool has one thread per core. With one CPU device per core (``make`` runs that way) every pool
thread runs a device program; when all of them reach such a call at once, no thread is left to run
the pieces and the process hangs for good. MuJoCo MJX's Newton solver factors one Hessian per robot
and physics step, so a quadruped batch on two devices of a 2-core machine hangs in its first chunk.

``install()`` re-registers the CPU lowering of the three primitives so that a batch becomes a loop
(``lax.map``) of the same LAPACK call on one matrix at a time, which jaxlib runs inline: the kernels
call LAPACK one matrix at a time either way, so the numbers are the same. (XLA's own ``cholesky``
op also avoids the pool, but made the quadruped's physics 2.3x slower.) ``occam_jax`` calls
:func:`install_if_needed` on import: it installs when the process asks for more than one CPU device
and jaxlib is older than 0.11.
"""
from __future__ import annotations

import math
import os
import re

import jax
from jax import lax
from jax._src.interpreters import mlir
from jax._src.lax import linalg

FIXED_IN = (0, 11)  # jaxlib runs these calls inline from this version on
PRIMITIVES = (linalg.cholesky_p, linalg.triangular_solve_p, linalg.lu_p)
_installed = False


def requested_cpu_devices(xla_flags: str | None = None) -> int:
    """CPU devices this process asks for (``--xla_force_host_platform_device_count`` in
    ``XLA_FLAGS`` or ``jax_num_cpu_devices``), read without starting the backend; 1 if neither."""
    flags = os.environ.get("XLA_FLAGS", "") if xla_flags is None else xla_flags
    found = re.findall(r"--xla_force_host_platform_device_count=(\d+)", flags)
    n = int(found[-1]) if found else 1
    configured = jax.config.jax_num_cpu_devices
    return max(n, configured) if configured and configured > 0 else n


def jaxlib_version() -> tuple[int, ...]:
    from jax._src.lib import version

    return tuple(version[:2])


def needed(xla_flags: str | None = None) -> bool:
    """Whether this process can hit the deadlock: several CPU devices on a jaxlib before 0.11."""
    return requested_cpu_devices(xla_flags) > 1 and jaxlib_version() < FIXED_IN


def _one_matrix_per_call(prim, lapack_rule):
    """A CPU lowering of ``prim`` that maps ``lapack_rule`` over the batch dims of its operands
    (all operands share them, each operand's last two dims are its matrix)."""

    def rule(ctx, *args, **params):
        batch = ctx.avals_in[0].shape[:-2]
        if math.prod(batch) <= 1:
            return lapack_rule(ctx, *args, **params)

        def looped(*xs):
            flat = [x.reshape((-1,) + x.shape[len(batch):]) for x in xs]
            outs = lax.map(lambda ms: prim.bind(*ms, **params), flat)
            if prim.multiple_results:
                return [o.reshape(batch + o.shape[1:]) for o in outs]
            return outs.reshape(batch + outs.shape[1:])

        return mlir.lower_fun(looped, multiple_results=prim.multiple_results)(ctx, *args)

    return rule


def install() -> None:
    """Lower Cholesky, triangular solve and LU on the CPU one matrix per LAPACK call. Idempotent;
    affects programs lowered after the call."""
    global _installed
    if _installed:
        return
    for prim in PRIMITIVES:
        lapack_rule = mlir._platform_specific_lowerings["cpu"][prim].rule
        mlir.register_lowering(prim, _one_matrix_per_call(prim, lapack_rule), platform="cpu")
    _installed = True


def installed() -> bool:
    return _installed


def install_if_needed() -> bool:
    """``install()`` when ``needed()``; returns whether the per-matrix lowerings are in place."""
    if needed():
        install()
    return _installed
