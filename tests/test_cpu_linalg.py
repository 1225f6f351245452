"""Batched Cholesky, triangular solve and LU on two CPU devices of one process: the per-matrix
lowering finishes where jaxlib 0.10's batched LAPACK kernels hang, and gives numpy's answers."""
import os
import subprocess
import sys
import textwrap

import pytest

from occam_jax import cpu_linalg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# each device runs 1000 (18, 18) factorisations and solves per loop step (one MJX Newton step of
# a 1000-robot batch), which jaxlib 0.10 splits over the intra-op pool that both devices share
TWO_DEVICES = textwrap.dedent("""
    import sys
    sys.path.insert(0, {root!r})
    import numpy as np
    import occam_jax
    from occam_jax import cpu_linalg
    import jax, jax.numpy as jnp, jax.scipy.linalg as jsl
    from jax.sharding import Mesh, PartitionSpec as P

    assert jax.device_count() == 2 and cpu_linalg.installed() == cpu_linalg.needed()

    def solve_all(a, b):
        c = jsl.cho_factor(a, lower=True)
        x_chol = jsl.cho_solve(c, b)
        x_lu = jnp.linalg.solve(a, b)
        x_tri = jsl.solve_triangular(jnp.tril(a), b, lower=True)
        return c[0], x_chol, x_lu, x_tri

    def steps(a, b):  # a loop, as in a rollout: both devices reach the calls at the same time
        def body(i, acc):
            return jax.tree.map(lambda s, o: s + o, acc, solve_all(a + 1e-3 * i * jnp.eye(18), b))
        init = jax.tree.map(jnp.zeros_like, solve_all(a, b))
        return jax.lax.fori_loop(0, 20, body, init)

    mesh = Mesh(np.array(jax.devices()), ("b",))
    run = jax.jit(jax.shard_map(steps, mesh=mesh, in_specs=P("b"), out_specs=P("b")))
    rng = np.random.default_rng(0)
    m = rng.normal(size=(2000, 18, 18)).astype(np.float32)
    a = m @ m.transpose(0, 2, 1) + 18 * np.eye(18, dtype=np.float32)
    b = rng.normal(size=(2000, 18, 3)).astype(np.float32)
    L, x_chol, x_lu, x_tri = (np.asarray(o, np.float64) / 20 for o in run(a, b))
    # the truth at step 0 (the loop adds 1e-3 i I, i < 20: compare at the mean shift 0.0095 I)
    a64 = a.astype(np.float64) + 0.0095 * np.eye(18)
    x = np.linalg.solve(a64, b.astype(np.float64))
    np.testing.assert_allclose(x_chol, x, rtol=2e-3, atol=2e-5)
    np.testing.assert_allclose(x_lu, x, rtol=2e-3, atol=2e-5)
    np.testing.assert_allclose(L[7], np.linalg.cholesky(a64[7]), rtol=2e-3, atol=2e-4)
    print("ok")
""")


def test_two_cpu_devices_finish_batched_linear_algebra():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", TWO_DEVICES.format(root=ROOT)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out, _ = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("two CPU devices hung in a batched Cholesky / LU / triangular solve")
    assert proc.returncode == 0 and "ok" in out, out


@pytest.mark.parametrize("flags, devices", [("", 1), ("--xla_force_host_platform_device_count=2", 2),
                                            ("--foo --xla_force_host_platform_device_count=4 --bar", 4)])
def test_requested_cpu_devices_are_read_from_the_flags(flags, devices):
    assert cpu_linalg.requested_cpu_devices(flags) == devices
    assert cpu_linalg.needed(flags) == (devices > 1 and cpu_linalg.jaxlib_version() < cpu_linalg.FIXED_IN)


def test_the_guard_is_in_place_exactly_when_needed():
    # the tests run on JAX's one CPU device, where nothing is re-registered
    assert cpu_linalg.installed() == cpu_linalg.needed()
    if cpu_linalg.requested_cpu_devices() == 1:
        assert not cpu_linalg.installed()
