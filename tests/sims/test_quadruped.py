"""Quadruped simulator tests (default model-predictive stance controller): walking in every gait,
payload, friction, standing, batching, crash handling.

One jitted, vmapped rollout of 1 s chunks (15 robots) is compiled once (module fixture) and
chained: 3 s for most tests, continued to 10 s for the long nominal walk; the walking criteria of
every gait on every slow test command, the single-call comparison and the WLS option are
``slow`` tests (``make test-slow``).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.quadruped import GAIT_NAMES, GAITS, NOMINAL_PARAMS, fixed_test_tasks, make_system, snap_gait
from sims.quadruped.go1 import TORQUE_LIMIT
from sims.quadruped.walk_check import gait_cases

NOM = np.asarray(NOMINAL_PARAMS, np.float32)
FWD = np.array([0.5, 0.0, 0.0], np.float32)
ZERO = np.zeros(3, np.float32)
# rows: nominal walking, +3 kg payload, very low friction, zero command, 5 % motor strength, then
# nominal robots on four of the paper's test commands
TRACK = np.array([[1.0, 0.0, 0.0], [0.2, 0.2, 0.0], [0.0, 0.5, 0.0], [0.75, 0.0, 0.3]], np.float32)
# ... then the other four gaits (pronk, bound, pace, gallop; other knobs nominal) at (0.5, 0, 0)
OTHER_GAITS = (0, 2, 3, 4)
# ... then nominal trot at the training box's low friction (0.3) on two commands
LOW_MU_CMDS = np.array([FWD, [0.0, 0.5, 0.0]], np.float32)
LOW_MU_ROWS = 5 + len(TRACK) + len(OTHER_GAITS) + np.arange(len(LOW_MU_CMDS))
THETAS = np.array([NOM, [3.0, 1.0, 1.0, 0.2], [0.0, 1.0, 0.05, 0.2], NOM, [0.0, 0.05, 1.0, 0.2]]
                  + [NOM] * (len(TRACK) + len(OTHER_GAITS)) + [[0.0, 1.0, 0.3, 0.2]] * len(LOW_MU_CMDS), np.float32)
CMDS = np.concatenate([np.array([FWD, FWD, FWD, ZERO, FWD], np.float32), TRACK,
                       np.tile(FWD, (len(OTHER_GAITS), 1)), LOW_MU_CMDS])
GAIT_ROW = {1: 0} | {g: 5 + len(TRACK) + i for i, g in enumerate(OTHER_GAITS)}
CHUNK = 50  # control steps per call of the compiled rollout (1 s)


@pytest.fixture(scope="module")
def sysm():
    return make_system()


def _gains(sysm):
    g = np.tile(np.asarray(sysm.nominal_gains, np.float32), (len(THETAS), 1))
    for gait, row in GAIT_ROW.items():
        g[row, 2:5] = GAITS[gait]
    return jnp.asarray(g)


def _chained(run, args, state, seconds):
    """``seconds`` 1 s calls of ``run`` from ``state``; returns (final state, logs joined in time)."""
    logs = []
    for _ in range(seconds):
        state, log = run(*args, state)
        logs.append(jax.tree.map(np.asarray, log))
    return state, jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *logs)


@pytest.fixture(scope="module")
def runner(sysm):
    st = sysm.init_state(NOM, FWD, jax.random.PRNGKey(0))
    states = jax.tree.map(lambda a: jnp.broadcast_to(a, (len(THETAS),) + a.shape), st)
    run = jax.jit(jax.vmap(lambda th, g, c, s: sysm.rollout(th, g, c, s, jax.random.PRNGKey(0), CHUNK)))
    return run, (jnp.asarray(THETAS), _gains(sysm), jnp.asarray(CMDS)), states


@pytest.fixture(scope="module")
def batch(runner):
    run, args, states = runner
    state, log = _chained(run, args, states, 3)
    return jax.tree.map(np.asarray, state), log, state


def test_interface(sysm):
    assert sysm.name == "quadruped" and sysm.n_gains == 7 and sysm.n_metrics == 5
    assert sysm.history_length == 20 and sysm.history_dim == 18 and sysm.task_dim == 3
    assert sysm.stance_controller == "mpc"
    with pytest.raises(ValueError):
        make_system(stance_controller="pid")
    assert sysm.params.dim == 4 and sysm.params.full.high[3] == 0.5
    assert hash(sysm) == hash(make_system())
    assert fixed_test_tasks().shape == (8, 3)
    keys = jax.random.split(jax.random.PRNGKey(1), 200)
    g = np.asarray(jax.jit(jax.vmap(sysm.sample_gains))(keys))
    assert sysm.gains.contains(g).all()
    assert (g >= np.array(sysm.sample_low) - 1e-6).all() and (g[:, [0, 1, 5, 6]] <= np.array(sysm.sample_high)[[0, 1, 5, 6]] + 1e-6).all()
    triples = {tuple(np.round(t, 3)) for t in g[:, 2:5]}
    assert triples <= {tuple(r) for r in GAITS} and len(triples) == 5
    tasks = np.asarray(jax.jit(jax.vmap(sysm.sample_task))(keys))
    assert (tasks >= np.array(sysm.task_low) - 1e-6).all() and (tasks <= np.array(sysm.task_high) + 1e-6).all()
    np.testing.assert_allclose(np.asarray(snap_gait(jnp.array([0.4, 0.1, 0.0]))), [0.5, 0.0, 0.0])
    # the reports' gait of a behaviour: each gait's triple, moved by less than half the distance
    # between gaits, is classed as that gait
    b = np.tile(np.asarray(sysm.nominal_gains, np.float32), (len(GAITS), 8, 1))
    b[..., 2:5] = GAITS[:, None, :] + np.asarray(jax.random.uniform(keys[0], (len(GAITS), 8, 3), minval=-0.05, maxval=0.05))
    np.testing.assert_array_equal(sysm.gain_class(b), np.repeat(np.arange(len(GAITS))[:, None], 8, axis=1))
    assert sysm.gain_class_names[sysm.gain_class(sysm.nominal_gains)] == "trot"


def test_nominal_walks_forward(batch):
    _, log, _ = batch
    assert not log.crashed[0].any()
    vx = log.row[0, 50:, 0]  # body-frame forward velocity after the first second
    assert 0.3 < vx.mean() < 0.7
    assert abs(log.row[0, 50:, 1].mean()) < 0.15
    assert log.height[0].min() > 0.2


@pytest.mark.parametrize("i", range(len(TRACK)))
def test_test_commands_tracked(batch, i):
    _, log, _ = batch
    k = 5 + i
    assert not log.crashed[k].any()
    v = log.row[k, 50:]  # after the first second: body-frame vx, vy and yaw rate
    np.testing.assert_allclose([v[:, 0].mean(), v[:, 1].mean(), v[:, 5].mean()], TRACK[i], atol=0.25)


def test_payload_lowers_body_and_raises_torque(batch):
    _, log, _ = batch
    assert not log.crashed[1].any()
    assert log.height[1, 25:].mean() < log.height[0, 25:].mean() - 0.01
    assert log.metric[1, :, 3].mean() > log.metric[0, :, 3].mean()


def test_low_friction_slips(batch):
    _, log, _ = batch
    assert log.metric[2, :, 0].mean() > 2.0 * log.metric[0, :, 0].mean()


@pytest.mark.parametrize("i", range(len(LOW_MU_CMDS)))
def test_low_training_friction_trot_walks(batch, i):
    # friction 0.3 (the training box's low end): the stance feet carry the planned forces without
    # sliding away (with one Newton iteration of the contact solver both fell within 2.5 s)
    _, log, _ = batch
    k = LOW_MU_ROWS[i]
    assert not log.crashed[k].any()
    v = log.row[k, 50:]
    np.testing.assert_allclose([v[:, 0].mean(), v[:, 1].mean()], LOW_MU_CMDS[i, :2], atol=0.25)


def test_zero_command_stays_put(batch):
    state, log, _ = batch
    assert not log.crashed[3].any()
    assert np.abs(log.row[3, :, :3].mean(axis=0)).max() < 0.1
    assert np.hypot(*state.qpos[3, :2]) < 0.3


def test_weak_motors_crash_with_finite_outputs(batch):
    state, log, _ = batch
    assert log.crashed[4, -1]
    assert np.isfinite(log.metric[4]).all() and np.isfinite(log.row[4]).all()
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(state))
    k = int(np.argmax(log.crashed[4]))
    np.testing.assert_array_equal(log.row[4, k:], 0.0)  # measured velocities/torques zero after the fall
    # ... while the torque metric is charged every joint at its limit
    np.testing.assert_allclose(log.metric[4, k:, 3], np.linalg.norm(TORQUE_LIMIT), rtol=1e-6)


def test_nominal_walks_10s(runner, batch):
    # the nominal robot walks on to 10 s (the same compiled 1 s rollout, continued from 3 s)
    run, args, _ = runner
    _, log3, state = batch
    _, log7 = _chained(run, args, state, 7)
    crashed = np.concatenate([log3.crashed[0], log7.crashed[0]])
    row = np.concatenate([log3.row[0], log7.row[0]])
    height = np.concatenate([log3.height[0], log7.height[0]])
    assert len(row) == 500 and not crashed[-1]
    assert 0.3 < float(row[50:, 0].mean()) < 0.7
    assert float(np.sqrt(np.mean(row[50:, 3] ** 2))) < 1.0  # no growing roll rocking (rad/s)
    assert float(height.min()) > 0.2


def test_batch_rows_independent(runner, batch):
    # a robot's trajectory does not depend on the other robots of the batch: the reversed batch
    # gives every robot the same first second
    run, (th, g, c), states = runner
    _, log = run(th[::-1], g[::-1], c[::-1], jax.tree.map(lambda a: a[::-1], states))
    np.testing.assert_allclose(np.asarray(log.row)[::-1], batch[1].row[:, :CHUNK], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("gait", [0, 1, 2, 3, 4])
def test_every_gait_walks(batch, gait):
    # each of the five gaits (other knobs nominal) walks 3 s from rest at (0.5, 0, 0): no fall,
    # the trunk stays up (the bound dips to ~0.16 m; a crash is < 0.12 m), and it moves forward
    # without drifting sideways
    _, log, _ = batch
    k = GAIT_ROW[gait]
    assert not log.crashed[k].any(), GAIT_NAMES[gait]
    assert log.height[k].min() > 0.15
    vx, vy = log.row[k, 50:, 0].mean(), log.row[k, 50:, 1].mean()
    assert vx > 0.1 and abs(vy) < 0.2, (GAIT_NAMES[gait], vx, vy)


@pytest.mark.parametrize("gait", [0, 1, 2, 3, 4])
def test_gait_tracks_forward_speed(batch, gait):
    # every gait tracks 0.5 m/s within 0.2 m/s after the first second
    _, log, _ = batch
    k = GAIT_ROW[gait]
    assert abs(log.row[k, 50:, 0].mean() - 0.5) < 0.2, GAIT_NAMES[gait]


@pytest.mark.slow
def test_wls_balance_controller_option_walks():
    sysm = make_system(stance_controller="wls")
    g = jnp.asarray(sysm.nominal_gains)
    st = sysm.init_state(NOM, FWD, jax.random.PRNGKey(0))
    _, log = jax.jit(lambda s: sysm.rollout(jnp.asarray(NOM), g, jnp.asarray(FWD), s, None, 150))(st)
    assert not bool(log.crashed[-1])
    assert 0.3 < float(log.row[50:, 0].mean()) < 0.7


@pytest.mark.slow
def test_vmap_equals_single_call(sysm, batch):
    # compared over the first 20 control steps: the contact-rich gait is chaotic, so batched and
    # unbatched float32 programs (different op order) drift apart by a few % over 3 s
    _, log, _ = batch
    g = jnp.asarray(sysm.nominal_gains)
    st = sysm.init_state(NOM, FWD, jax.random.PRNGKey(0))
    one = jax.jit(lambda th, c, s: sysm.run_steps(th, g, c, s, jax.random.PRNGKey(0), 20))
    seg = one(jnp.asarray(THETAS[1]), jnp.asarray(CMDS[1]), st)
    np.testing.assert_allclose(np.asarray(seg.metrics[:4]), log.metric[1, :20].mean(axis=0), rtol=1e-3, atol=1e-4)
    assert float(seg.metrics[sysm.survival_metric]) == 1.0
    np.testing.assert_allclose(np.asarray(seg.context.history), log.row[1, :20], rtol=1e-3, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(seg.context.task), CMDS[1])
    assert seg.context.history.shape == (20, 18) and not bool(seg.crashed)




# the walking criteria (issue): each gait, other knobs nominal, nominal robot, 10 s from rest on every
# test command with speed <= 1 m/s (trot also (2, 0, 0) and (1, 0, 2)): no fall, mean forward speed
# after the first second within 0.15 m/s of the command (NOTES.md's walking table).
CASES = [(GAIT_NAMES[g], tuple(float(x) for x in c)) for g, c in gait_cases()]


@pytest.fixture(scope="module")
def criteria(sysm):
    g0 = np.asarray(sysm.nominal_gains, np.float32)
    gains = np.stack([np.concatenate([g0[:2], GAITS[GAIT_NAMES.index(n)], g0[5:]]) for n, _ in CASES])
    cmds = np.asarray([c for _, c in CASES], np.float32)
    st = sysm.init_state(NOM, FWD, None)
    run = jax.jit(jax.vmap(lambda g, c: sysm.rollout(jnp.asarray(NOM), g, c, st, None, 500)))
    _, log = run(jnp.asarray(gains), jnp.asarray(cmds))
    return {case: (bool(log.crashed[i, -1]), float(np.asarray(log.row[i, 50:, 0]).mean()))
            for i, case in enumerate(CASES)}


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}-{c[1]}")
def test_gait_walks_10s_and_tracks_speed(criteria, case):
    fell, vx = criteria[case]
    assert not fell, case
    assert abs(vx - case[1][0]) <= 0.15, (case, vx)
