"""Crash rates behind NOTES.md: ``python -m sims.quadruped.robustness [n_random] [n_robots] [stance]``.

Two fixed sets of runs, all from rest:
  * random: ``n_random`` behaviours from ``sample_gains`` on random training-box robots with
    random training commands, one 3 s segment each (PRNGKey(seed));
  * nominal: the nominal behaviour on ``n_robots`` random training-box robots x the 8 test
    commands, 10 s each.
Both sets use one compiled program (1 s chunks of the same batch shape, chained).  ``sweep``
runs several ``Tuning`` variants side by side in the same program (vmapped over the tuning).
"""
from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import gait
from .system import TEST_COMMANDS, make_system


def cases(sysm, n_random: int = 128, n_robots: int = 16, seed: int = 0):
    """(theta, gains, command) arrays of the random set and of the nominal set."""
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    theta_r = sysm.params.sample_train(k[0], (n_random,))
    gains_r = jax.vmap(sysm.sample_gains)(jax.random.split(k[1], n_random))
    cmd_r = jax.vmap(sysm.sample_task)(jax.random.split(k[2], n_random))
    robots = sysm.params.sample_train(k[3], (n_robots,))
    cmds = jnp.asarray(TEST_COMMANDS, jnp.float32)
    theta_n = jnp.repeat(robots, len(cmds), axis=0)
    cmd_n = jnp.tile(cmds, (n_robots, 1))
    gains_n = jnp.tile(jnp.asarray(sysm.nominal_gains, jnp.float32), (len(theta_n), 1))
    return (theta_r, gains_r, cmd_r), (theta_n, gains_n, cmd_n)


def _stack(tunings, reps):
    """One Tuning whose leaves are (len(tunings) * reps,) arrays, variant-major."""
    return jax.tree.map(lambda *xs: jnp.repeat(jnp.asarray(xs, jnp.float32), reps), *tunings)


def sweep(tunings=None, n_random: int = 128, n_robots: int = 16, seed: int = 0, random_s: float = 3.0,
          nominal_s: float = 10.0, **options) -> list[dict]:
    """Crash rates of each Tuning in ``tunings`` (default: the system's own) on the two fixed sets."""
    sysm = make_system(**options)
    tunings = [sysm.tuning] if tunings is None else list(tunings)
    (th_r, g_r, c_r), (th_n, g_n, c_n) = cases(sysm, n_random, n_robots, seed)
    v = len(tunings)
    chunk = int(round(1.0 / sysm.ctrl_dt))
    st0 = sysm.init_state(th_r[0], c_r[0], None)

    def one(th, g, c, tn, st):
        s, log = sysm.rollout(th, g, c, st, None, chunk, tuning=tn)
        return s, jnp.min(log.height)

    run = jax.jit(jax.vmap(one))
    out = []
    t0 = time.perf_counter()
    for th, g, c, secs in ((th_r, g_r, c_r, random_s), (th_n, g_n, c_n, nominal_s)):
        n = len(th)
        tile = lambda a: jnp.tile(a, (v, 1))  # noqa: E731
        args = (tile(th), tile(g), tile(c), _stack(tunings, n))
        st = jax.tree.map(lambda a: jnp.broadcast_to(a, (v * n,) + a.shape), st0)
        fall = np.full(v * n, np.nan)
        for i in range(int(round(secs))):
            st, _ = run(*args, st)
            cr = np.asarray(st.crashed)
            fall = np.where(cr & np.isnan(fall), i + 1.0, fall)
        out.append(np.asarray(st.crashed).reshape(v, n))
    wall = time.perf_counter() - t0
    g_np = np.asarray(g_r)
    gait_idx = sysm.gain_class(g_np)
    res = []
    for j, tn in enumerate(tunings):
        cr_r, cr_n = out[0][j], out[1][j]
        res.append(dict(
            tuning=tn, random_crash=float(cr_r.mean()), nominal_crash=float(cr_n.mean()),
            random_by_gait={name: (int(cr_r[gait_idx == i].sum()), int((gait_idx == i).sum()))
                            for i, name in enumerate(gait.GAIT_NAMES)},
            nominal_by_command=cr_n.reshape(n_robots, len(TEST_COMMANDS)).mean(0),
            random_crashed=cr_r, nominal_crashed=cr_n, wall_s=wall))
    res[0]["random_cases"] = (np.asarray(th_r), g_np, np.asarray(c_r))
    res[0]["nominal_cases"] = (np.asarray(th_n), np.asarray(c_n))
    return res


def terciles(values, crashed):
    """Crash rate in the low / mid / high third of ``values``."""
    q = np.quantile(values, [1 / 3, 2 / 3])
    b = np.digitize(values, q)
    return [float(crashed[b == i].mean()) for i in range(3)]


def report(r: dict) -> str:
    lines = [f"random 3 s segments: crash {r['random_crash']:.3f}  by gait "
             + ", ".join(f"{k} {a}/{n}" for k, (a, n) in r["random_by_gait"].items()),
             f"nominal, training robots x 8 test commands, 10 s: crash {r['nominal_crash']:.3f}  per command "
             + " ".join(f"{x:.2f}" for x in r["nominal_by_command"])]
    if "random_cases" in r:
        th, g, c = r["random_cases"]
        cr = r["random_crashed"]
        cols = {"body_height": g[:, 0], "step_freq": g[:, 1], "swing": g[:, 5], "width": g[:, 6],
                "payload": th[:, 0], "strength": th[:, 1], "friction": th[:, 2], "|vx|": np.abs(c[:, 0]),
                "|vy|": np.abs(c[:, 1]), "|wz|": np.abs(c[:, 2])}
        lines.append("random crash by tercile (low/mid/high): "
                     + ", ".join(f"{k} " + "/".join(f"{x:.2f}" for x in terciles(v, cr)) for k, v in cols.items()))
        thn, _ = r["nominal_cases"]
        crn = r["nominal_crashed"]
        lines.append("nominal crash by tercile: " + ", ".join(
            f"{k} " + "/".join(f"{x:.2f}" for x in terciles(thn[:, i], crn))
            for i, k in enumerate(("payload", "strength", "friction"))))
    return "\n".join(lines)


def main(argv):
    n_random = int(argv[0]) if argv else 128
    n_robots = int(argv[1]) if len(argv) > 1 else 16
    opts = {"stance_controller": argv[2]} if len(argv) > 2 else {}
    r = sweep(None, n_random, n_robots, **opts)[0]
    print(report(r))
    print(f"wall {r['wall_s']:.0f} s (incl. compile)")


if __name__ == "__main__":
    main(sys.argv[1:])
