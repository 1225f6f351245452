"""Walking checks behind NOTES.md: ``python -m sims.quadruped.walk_check [seconds] [n_robots] [stance]``.

One vmapped, jitted rollout (one compile) of
  * every gait (other knobs nominal) on the nominal robot for each test command with speed <= 1 m/s,
    trot also at (2, 0, 0) and (1, 0, 2): fall yes/no, mean tracking error after the first second;
  * the nominal behaviour on ``n_robots`` random training-box robots x the 8 test commands: the
    fraction of runs that crash.
All runs start from rest.
"""
from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from .gait import GAIT_NAMES, GAITS
from .system import NOMINAL_PARAMS, TEST_COMMANDS, make_system


def gait_cases():
    """(gait index, command) pairs of the walking criteria."""
    slow = [c for c in TEST_COMMANDS if np.hypot(c[0], c[1]) <= 1.0 and abs(c[2]) <= 1.0]
    fast = [c for c in TEST_COMMANDS if c not in slow]  # (2, 0, 0) and (1, 0, 2): trot only
    return [(g, c) for g in range(len(GAITS)) for c in slow] + [(1, c) for c in fast]


def run_checks(seconds: float = 10.0, n_robots: int = 16, seed: int = 0, **options) -> dict:
    sysm = make_system(**options)
    n_steps = int(round(seconds / sysm.ctrl_dt))
    g0 = np.asarray(sysm.nominal_gains, np.float32)
    cases = gait_cases()
    gains_a = np.stack([np.concatenate([g0[:2], GAITS[g], g0[5:]]) for g, _ in cases]).astype(np.float32)
    cmds_a = np.asarray([c for _, c in cases], np.float32)
    theta_a = np.tile(np.asarray(NOMINAL_PARAMS, np.float32), (len(cases), 1))
    thetas = np.asarray(sysm.params.sample_train(jax.random.PRNGKey(seed), (n_robots,)), np.float32)
    cmds = np.asarray(TEST_COMMANDS, np.float32)
    theta_b = np.repeat(thetas, len(cmds), axis=0)
    cmds_b = np.tile(cmds, (n_robots, 1))
    gains_b = np.tile(g0, (len(theta_b), 1))
    theta = jnp.asarray(np.concatenate([theta_a, theta_b]))
    gains = jnp.asarray(np.concatenate([gains_a, gains_b]))
    cmd = jnp.asarray(np.concatenate([cmds_a, cmds_b]))
    st = sysm.init_state(theta[0], cmd[0], None)
    run = jax.jit(jax.vmap(lambda th, g, c: sysm.rollout(th, g, c, st, None, n_steps)))
    t0 = time.perf_counter()
    _, log = jax.block_until_ready(run(theta, gains, cmd))
    wall = time.perf_counter() - t0
    crashed = np.asarray(log.crashed[:, -1])
    fall_t = np.where(crashed, np.argmax(np.asarray(log.crashed), axis=1) * sysm.ctrl_dt, np.nan)
    row = np.asarray(log.row[:, int(round(1.0 / sysm.ctrl_dt)):])
    meas = np.stack([row[..., 0].mean(1), row[..., 1].mean(1), row[..., 5].mean(1)], axis=1)
    na = len(cases)
    table = [dict(gait=GAIT_NAMES[g], command=tuple(float(x) for x in c), fell=bool(crashed[i]),
                  fall_s=float(fall_t[i]), error=tuple(float(x) for x in meas[i] - cmds_a[i]))
             for i, (g, c) in enumerate(cases)]
    nominal = crashed[na:].reshape(n_robots, len(cmds))
    return dict(table=table, nominal_crash_rate=float(nominal.mean()), nominal_crash_per_command=nominal.mean(0),
                wall_s=wall, seconds=seconds, n_robots=n_robots)


def main(argv):
    seconds = float(argv[0]) if argv else 10.0
    n = int(argv[1]) if len(argv) > 1 else 16
    opts = {"stance_controller": argv[2]} if len(argv) > 2 else {}
    out = run_checks(seconds, n, **opts)
    print(f"{'gait':7s} {'command':18s} fall   err vx / vy / wz (mean after 1 s)")
    for r in out["table"]:
        e = r["error"]
        fell = f"{r['fall_s']:.2f}s" if r["fell"] else "no"
        print(f"{r['gait']:7s} {str(r['command']):18s} {fell:6s} {e[0]:+.2f} / {e[1]:+.2f} / {e[2]:+.2f}")
    print(f"nominal behaviour, {n} training-box robots x 8 test commands, {seconds:g} s: crash rate "
          f"{out['nominal_crash_rate']:.3f}; per command {np.round(out['nominal_crash_per_command'], 2)}")
    print(f"wall {out['wall_s']:.0f} s (incl. compile)")


if __name__ == "__main__":
    main(sys.argv[1:])
