"""Race car: track generation, physical truths of the car model, and the System contract.

Kept small for a 2-core CPU: compiled functions are shared through module-scope fixtures.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import get_system
from sims.racecar import controller as ctl
from sims.racecar import dynamics as dyn
from sims.racecar import track as trk

N_STEPS = 120  # every dynamics rollout has this length (one compilation)
TRAIN_CARS = np.array(
    [(0.02, 4e4, 400.0), (0.01, 2.5e4, 250.0), (0.03, 4.5e4, 450.0), (0.03, 2.5e4, 250.0),
     (0.01, 4.5e4, 450.0), (0.02, 3e4, 300.0), (0.015, 3.5e4, 350.0), (0.025, 4e4, 280.0)],
    np.float32,
)


@pytest.fixture(scope="module")
def system():
    return get_system("racecar", bank_size=8)


@pytest.fixture(scope="module")
def bank(system):
    return system.task_bank()


@pytest.fixture(scope="module")
def drive():
    """drive(theta, car0, controls (N_STEPS, 3) [steer, gas, brake], on_road (4,)) -> (states, infos)."""

    @jax.jit
    def f(theta, car0, controls, on_road):
        cp = dyn.car_params(theta)

        def body(car, u):
            car, info = dyn.step(cp, car, u[0], u[1], u[2], on_road)
            return car, (car, info)

        return jax.lax.scan(body, car0, controls)[1]

    return f


def _moving(theta, speed, steer=0.0):
    """Car heading +y at ``speed`` with freely rolling wheels (omega r = v) and steer angle set."""
    cp = dyn.car_params(jnp.asarray(theta))
    car = dyn.rest_state(cp, 0.0, 0.0, 0.0)
    omega = jnp.full(4, speed / cp.wheel_radius, jnp.float32)
    return car._replace(vy=jnp.float32(speed), omega=omega, steer=jnp.float32(steer))


def _controls(steer=0.0, gas=0.0, brake=0.0):
    return jnp.tile(jnp.array([steer, gas, brake], jnp.float32), (N_STEPS, 1))


ON_ROAD = jnp.ones(4, bool)


# -- tracks ------------------------------------------------------------------------------------
def test_track_deterministic_closed_and_gym_like():
    t = trk.make_tracks([3, 3, 7])
    for f in t._fields:
        np.testing.assert_array_equal(getattr(t, f)[0], getattr(t, f)[1])
    assert not np.array_equal(t.table[0], t.table[2])
    for k in (0, 2):
        n = int(t.n[k])
        assert 200 <= n <= trk.MAX_WAYPOINTS
        xy = np.stack([t.x[k, :n], t.y[k, :n]], 1)
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        np.testing.assert_allclose(step, trk.DETAIL_STEP, rtol=1e-4)  # gym's fixed detail step
        assert np.linalg.norm(xy[-1] - xy[0]) <= 2 * trk.DETAIL_STEP + 1e-3  # the lap closes
        # gym limits the heading change per step to the turn rate (the glued closure excepted)
        assert np.all(t.turn[k, 1 : n - 1] <= trk.TURN_RATE + 1e-4)
        # the start lies on the fixed start radius side: checkpoint 0 sits at radius 1.5 * 150
        assert 150.0 < np.linalg.norm(xy[0]) < 260.0
        # wrap rows repeat the lap's start; spawn heading points along the track
        np.testing.assert_array_equal(t.table[k, n : n + trk.WRAP], t.table[k, : trk.WRAP])
        fx, fy = -math.sin(t.beta0[k]), math.cos(t.beta0[k])
        d = (xy[1] - xy[0]) / np.linalg.norm(xy[1] - xy[0])
        assert fx * d[0] + fy * d[1] > 0.95


def test_bank_cached_and_sample_task_deterministic(system, bank):
    assert system.task_bank() is bank
    assert bank.table.shape == (8, trk.ROWS, 4) and bank.n.shape == (8,)
    a = system.sample_task(jax.random.PRNGKey(1))
    b = system.sample_task(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a.table, b.table)
    assert int(a.seed) in range(8)
    np.testing.assert_array_equal(a.table, bank.table[int(a.seed)])


def _locate_full_view(ids, cols, px, py):
    """Reference ``locate``: the neighbours of the nearest waypoint picked by masked sums."""
    m = trk.VIEW - 2
    wx, wy = cols[trk.X], cols[trk.Y]
    j = trk.first_argmin((wx[1 : m + 1] - px) ** 2 + (wy[1 : m + 1] - py) ** 2)
    sel = jnp.arange(m) == j
    (ax, bx, cx), (ay, by, cy) = ([trk.pick(w[k : k + m], sel) for k in range(3)] for w in (wx, wy))
    d1, s1, _, _ = trk._segment(ax, ay, bx, by, px, py)
    d2, s2, _, _ = trk._segment(bx, by, cx, cy, px, py)
    return ids[1] + j, jnp.where(d1 <= d2, s1, s2), trk.pick(cols[trk.CURV][1 : m + 1], sel)


def _cone_full_view(ids, cols, px, py, fx, fy, target, tx, ty):
    """Reference ``cone_target``: every CONE_VIEW column is tested."""
    ids, cols = ids[ctl.CONE_VIEW], cols[:, ctl.CONE_VIEW]
    dx, dy = cols[trk.X] - px, cols[trk.Y] - py
    along = (dx - fx) * fx + (dy - fy) * fy
    across = jnp.abs((dx - fx) * fy - (dy - fy) * fx)
    ok = (ids > target) & (ids < target + ctl.TARGET_WINDOW)
    ok &= (along >= 0) & (along <= ctl.CONE_HEIGHT) & (across < along / ctl.CONE_HEIGHT * ctl.CONE_WIDTH)
    d2 = jnp.where(ok, dx * dx + dy * dy, -1.0)
    best = ok & (d2 == jnp.max(d2))
    new = jnp.min(jnp.where(best, ids, jnp.iinfo(jnp.int32).max))
    found = best.any()
    sel = ids == new
    return (jnp.where(found, new, target), jnp.where(found, trk.pick(cols[trk.X], sel), tx),
            jnp.where(found, trk.pick(cols[trk.Y], sel), ty))


def test_local_lookups_match_full_view_search(bank):
    """``locate`` reads the nearest waypoint's neighbours with one slice and ``cone_target``
    tests only the columns that can hold a new target; both pick what a search over the whole
    view picks, for cars near and off the centreline and targets behind, near and far ahead
    (eager, op by op, so both sides round alike)."""
    k = jax.random.split(jax.random.PRNGKey(5), 6)
    n_cases = 256
    track = jax.tree.map(lambda a: a[jax.random.randint(k[0], (n_cases,), 0, 8)], bank)
    idx = jax.random.randint(k[1], (n_cases,), 0, 400) % track.n
    near = idx + jax.random.randint(k[2], (n_cases,), 0, 4)
    wx, wy = jax.vmap(trk.waypoint)(track, near)
    px, py = (w + jax.random.uniform(kk, (n_cases,), minval=-8.0, maxval=8.0) for w, kk in zip((wx, wy), k[3:5]))
    angle = jax.random.uniform(k[5], (n_cases,), minval=-math.pi, maxval=math.pi)
    fx, fy = dyn.forward(angle)
    target = idx + jax.random.randint(jax.random.fold_in(k[0], 1), (n_cases,), -8, 16)
    tx, ty = jax.vmap(trk.waypoint)(track, target)
    ids, cols = jax.vmap(trk.view)(track, idx)
    got = jax.vmap(trk.locate)(ids, cols, px, py)
    ref = jax.vmap(_locate_full_view)(ids, cols, px, py)
    for a, b in zip((got[0], got[1], got[3]), ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    got = jax.vmap(ctl.cone_target)(ids, cols, px, py, fx, fy, target, tx, ty)
    ref = jax.vmap(_cone_full_view)(ids, cols, px, py, fx, fy, target, tx, ty)
    for a, b in zip(got[:3], ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert 0.2 < float(np.mean(np.asarray(got[0]) != np.asarray(target))) < 1.0  # new targets found, and not always


def test_materialize_is_exact():
    x = jax.random.normal(jax.random.PRNGKey(0), (64, 4)) * jnp.logspace(-30, 30, 4)
    a, b = jax.jit(dyn.materialize)(x, jnp.float32(2.5))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(b), np.full((64, 4), 2.5, np.float32))


# -- car physics -------------------------------------------------------------------------------
def test_full_throttle_speed_rises_with_engine_power(drive):
    v_end, a_max = [], []
    for power in (2e4, 3.5e4, 5e4):
        theta = jnp.array([0.02, power, 400.0])
        states, _ = drive(theta, _moving(theta, 0.0), _controls(gas=1.0), ON_ROAD)
        v = np.hypot(np.asarray(states.vx), np.asarray(states.vy))
        v_end.append(v[-1])
        a_max.append(np.max(np.diff(v)) * 75.0)
        # only the two rear wheels drive: the forward push never exceeds 2 mu
        cp = dyn.car_params(theta)
        assert a_max[-1] <= 2 * 400.0 / float(cp.mass) * (1 + 1e-3)
    assert v_end[0] < v_end[1] < v_end[2] < 2.0 * 75.0  # below Box2D's per-step translation cap
    assert v_end[0] > 30.0


def test_lateral_grip_caps_cornering(drive):
    peak = {}
    for mu in (250.0, 450.0):
        theta = jnp.array([0.02, 4e4, mu])
        states, infos = drive(theta, _moving(theta, 60.0, steer=0.4), _controls(steer=0.4), ON_ROAD)
        vx, vy = np.asarray(states.vx), np.asarray(states.vy)
        ax, ay = np.diff(vx) * 75.0, np.diff(vy) * 75.0
        a_lat = np.abs(ax * vy[1:] - ay * vx[1:]) / np.hypot(vx[1:], vy[1:])
        cap = 4 * mu / float(dyn.car_params(theta).mass)
        assert a_lat.max() <= cap * (1 + 1e-3)  # four tyres, each limited to mu
        assert a_lat.max() >= 0.5 * cap  # the turn at full lock is grip-limited
        assert np.asarray(infos.slip).any()
        peak[mu] = a_lat.max()
    assert peak[450.0] > 1.3 * peak[250.0]


def test_free_rolling_conserves_momentum(drive):
    theta = jnp.array([0.02, 4e4, 400.0])
    mass = float(dyn.car_params(theta).mass)
    for on_road in (ON_ROAD, jnp.zeros(4, bool)):
        states, infos = drive(theta, _moving(theta, 50.0), _controls(), on_road)
        p = mass * np.stack([np.asarray(states.vx), np.asarray(states.vy)], 1)
        np.testing.assert_allclose(p, np.tile([0.0, mass * 50.0], (N_STEPS, 1)), atol=1e-3 * mass)
        np.testing.assert_allclose(np.asarray(states.ang_vel), 0.0, atol=1e-5)
        np.testing.assert_allclose(np.asarray(infos.demand), 0.0, atol=1e-2)
        np.testing.assert_allclose(float(states.y[-1]) - float(states.y[0]), 50.0 * (N_STEPS - 1) / 75.0, rtol=1e-4)


def test_slip_flag_when_demand_exceeds_friction(drive):
    low = jnp.array([0.02, 4e4, 200.0])
    _, info = drive(low, _moving(low, 0.0), _controls(gas=1.0), ON_ROAD)
    slip, skid = np.asarray(info.slip), np.asarray(info.skid)
    assert slip[:5].any() and skid.any()
    # the applied force never exceeds the limit; the flag marks exactly the saturated wheels
    force = np.hypot(np.asarray(info.fx), np.asarray(info.fy))
    assert np.all(force <= 200.0 * (1 + 1e-4))
    np.testing.assert_array_equal(slip, np.asarray(info.demand) > 200.0)
    # on grass the limit is 0.6 mu
    _, info = drive(low, _moving(low, 0.0), _controls(gas=1.0), jnp.zeros(4, bool))
    assert np.all(np.hypot(np.asarray(info.fx), np.asarray(info.fy)) <= 0.6 * 200.0 * (1 + 1e-4))
    # gentle throttle at high friction never slips
    high = jnp.array([0.02, 4e4, 500.0])
    _, info = drive(high, _moving(high, 0.0), _controls(gas=0.02), ON_ROAD)
    assert not np.asarray(info.slip).any()


# -- the System --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def segments(system, bank):
    """Two consecutive nominal-gain segments for the 8 TRAIN_CARS on bank tracks 0..7 (vmapped)."""

    def two(theta, gains, task):
        a = system.run_segment(theta, gains, task, system.init_state(theta, task))
        return a, system.run_segment(theta, gains, task, a.state)

    gains = jnp.broadcast_to(jnp.asarray(system.nominal_gains), (8, 6))
    return jax.jit(jax.vmap(two))(jnp.asarray(TRAIN_CARS), gains, bank)


def test_system_contract(system):
    assert hash(system) == hash(get_system("racecar", bank_size=8))
    assert system.params.names == ("size", "engine_power", "friction_limit")
    assert system.n_gains == 6 and system.history_dim == 6 and system.task_dim == 25
    system.check_gains(np.asarray(system.nominal_gains))
    with pytest.raises(ValueError):
        get_system("racecar", braking="never")
    with pytest.raises(ValueError):
        get_system("racecar", no_such_option=1)


def test_nominal_gains_drive_training_cars(segments):
    a, b = segments
    assert not np.asarray(a.crashed).any() and not np.asarray(b.crashed).any()
    for seg in (a, b):
        m = np.asarray(seg.metrics)
        assert m.shape == (8, 4) and np.all(np.isfinite(m))
        assert np.all(m[:, 3] == 1.0)  # survived
        assert np.all(m[:, 0] < trk.HALF_WIDTH)  # mean |lateral error| stays on the road
        assert np.all((m[:, 1] >= 0) & (m[:, 1] <= 1)) and np.all(m[:, 2] > 5.0)
        assert seg.context.history.shape == (8, 25, 6) and seg.context.task.shape == (8, 25)
    # reset-free: each segment moves the car's nearest waypoint 75 on (a few more if the last
    # step's nearest waypoint jumps, e.g. across the inside of a hairpin)
    for start, seg in ((0, a), (np.asarray(a.state.idx), b)):
        moved = np.asarray(seg.state.idx) - start
        assert np.all((moved >= 75) & (moved <= 80))


def test_vmap_matches_single_calls(system):
    key = jax.random.PRNGKey(3)
    theta = system.params.sample_train(key, (8,))
    gains = system.gains.sample(jax.random.fold_in(key, 1), (8,))
    # batched and unbatched programs fuse differently, so float32 rounding differs and the closed
    # loop amplifies it: over a third of a segment (24 waypoints) it stays within a small tolerance
    # whatever the compiler's optimisation level (over the full 75 the gap reached 7 % in a metric
    # without LLVM's optimisation passes); compare to that tolerance, not bit for bit
    short = dataclasses.replace(system, segment_length=24, task_dim=8)
    short_bank = short.task_bank()

    def seg(th, g, task):
        return short.run_segment(th, g, task, short.init_state(th, task))

    batched = jax.jit(jax.vmap(seg))(theta, gains, short_bank)
    single = jax.jit(seg)
    for i in range(8):
        one = single(theta[i], gains[i], trk.take(short_bank, i))
        np.testing.assert_allclose(np.asarray(one.metrics), np.asarray(batched.metrics[i]), rtol=1e-2, atol=1e-3)
        assert bool(one.crashed) == bool(batched.crashed[i])
        assert abs(int(one.state.steps) - int(batched.state.steps[i])) <= 2
        np.testing.assert_allclose(np.asarray(one.context.task), np.asarray(batched.context.task[i]), atol=1e-6)


def test_crash_is_flagged_with_finite_metrics(system, bank):
    reckless = jnp.array([0.5, 0.01, 1.0, 0.02, 200.0, 1.0])  # full gas, no speed cap, barely brakes
    theta = jnp.asarray(TRAIN_CARS[0])
    task = trk.take(bank, 0)
    s = jax.jit(lambda: system.run_segment(theta, reckless, task, system.init_state(theta, task)))()
    assert bool(s.crashed) and float(s.metrics[system.survival_metric]) == 0.0
    assert np.all(np.isfinite(np.asarray(s.metrics)))
    assert np.all(np.isfinite(np.asarray(s.context.history))) and np.all(np.isfinite(np.asarray(s.context.task)))
    # the uncovered part of the segment is charged the worst case: a crash scores below the
    # nominal controller on every metric's "good" direction (more error, more slip, less speed)
    nominal = jnp.asarray(system.nominal_gains)
    ok = jax.jit(lambda: system.run_segment(theta, nominal, task, system.init_state(theta, task)))()
    assert not bool(ok.crashed) and float(ok.metrics[system.survival_metric]) == 1.0
    progress = (int(s.state.idx) - 0) / system.segment_length
    assert progress < 1.0
    reward = lambda m: float(np.asarray(system.cost_weights) @ np.asarray(system.invert(m)))  # noqa: E731
    assert reward(s.metrics) < reward(ok.metrics)
    assert float(s.metrics[0]) >= (1 - progress) * system.crash_distance - 1e-4


def test_crash_rules_stop_and_flag_segments_as_the_step_log_says(system, bank):
    """Against the step log of the same controller (``rollout``, which ignores the segment end):
    "any_step" stops at the first step 15 off the centreline; "final" drives on to max_steps and
    flags a crash only when the controller's last target offset is >= crash_distance; with the
    nominal gains both rules give the same finished segment."""
    final = get_system("racecar", bank_size=8, crash_rule="final", crash_distance=5.0)
    theta = jnp.asarray(TRAIN_CARS[0])
    reckless = jnp.array([0.5, 0.01, 1.0, 0.02, 200.0, 1.0])

    def segment(sys):
        return jax.jit(lambda g, task: sys.run_segment(theta, g, task, sys.init_state(theta, task)))

    any_step, final_rule = segment(system), segment(final)
    log_of = jax.jit(lambda g, task: system.rollout(theta, g, task, system.init_state(theta, task),
                                                    system.max_steps)[1])
    for i in (0, 2):
        task = trk.take(bank, i)
        log = jax.tree.map(np.asarray, log_of(reckless, task))
        off = np.flatnonzero(np.abs(log["lateral_error"]) >= system.crash_distance)
        assert off.size and np.all(log["idx"] < system.segment_length)  # leaves the road, never finishes
        a, f = any_step(reckless, task), final_rule(reckless, task)
        assert bool(a.crashed) and abs(int(a.state.steps) - (off[0] + 1)) <= 2
        assert int(f.state.steps) == system.max_steps
        last = abs(float(log["lat"][-1]))
        assert abs(last - final.crash_distance) > 1.0  # far from the threshold: round-off cannot flip it
        assert bool(f.crashed) == (last >= final.crash_distance)
        nominal = jnp.asarray(system.nominal_gains)
        a, f = any_step(nominal, task), final_rule(nominal, task)
        assert not bool(a.crashed) and not bool(f.crashed) and int(a.state.steps) == int(f.state.steps)
        np.testing.assert_array_equal(np.asarray(a.metrics), np.asarray(f.metrics))
    with pytest.raises(ValueError, match="crash_rule"):
        get_system("racecar", crash_rule="sometimes")


def test_history_is_the_real_last_steps(system, bank):
    theta = jnp.asarray(TRAIN_CARS[0])
    gains = jnp.asarray(system.nominal_gains)
    task = trk.take(bank, 1)
    st = system.init_state(theta, task)
    seg = jax.jit(system.run_segment)(theta, gains, task, st)
    k = int(seg.state.steps)
    _, log = jax.jit(lambda: system.rollout(theta, gains, task, st, k))()
    expect = np.stack([np.asarray(log[n][-25:]) for n in system.history_names], axis=1)
    hist = np.asarray(seg.context.history)
    np.testing.assert_allclose(hist, expect, rtol=1e-3, atol=1e-4)  # scan vs while_loop rounding
    assert np.all(hist[:, 0] > 1.0)  # a moving car, not zero padding
    # metrics are the means of the logged quantities over the segment
    m = np.asarray(seg.metrics)
    np.testing.assert_allclose(m[0], np.abs(np.asarray(log["lateral_error"])).mean(), rtol=1e-4)
    np.testing.assert_allclose(m[2], np.asarray(log["speed"]).mean(), rtol=1e-4)


def test_contexts_hold_track_curvature(system, bank, segments):
    task = trk.take(bank, 2)
    theta = jnp.asarray(TRAIN_CARS[2])
    ctx = system.initial_context(theta, task, system.init_state(theta, task))
    np.testing.assert_array_equal(np.asarray(ctx.history), 0.0)
    feat = np.asarray(ctx.task)
    assert feat.shape == (25,) and feat[0] == 0.0
    n = int(task.n)
    np.testing.assert_allclose(feat[1:], np.asarray(task.turn)[np.arange(3, 75, 3) % n], rtol=1e-6)
    # after a segment, the features are read from where the car ended
    a, _ = segments
    end = int(a.state.idx[2])
    np.testing.assert_allclose(np.asarray(a.context.task[2])[1:], np.asarray(task.turn)[(end + np.arange(3, 75, 3)) % n], rtol=1e-6)
