"""Quadrotor simulator tests: closed-form physics truths, tracking, batching, crash handling,
MJX-vs-analytic agreement, L1 sign/frame, samplers, and (optional) rotorpy agreement.

MJX compiles are slow on CPU, so the jitted functions are module-scope fixtures shared by tests.
"""
import copy
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.quadrotor import NOMINAL, can_hover, fixed_test_tasks, make_system, make_task
from sims.quadrotor import params as QP
from sims.quadrotor import rigid_body as RB

G = 9.81
NOM = jnp.array(NOMINAL, jnp.float32)
ELLIPSE = make_task([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.3, 0.3, 0.3])  # 1 m / 0.3 Hz
HOVER_TASK = make_task([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
KEY = jax.random.PRNGKey(0)


@pytest.fixture(scope="module")
def mjx_sys():
    return make_system(backend="mjx")


@pytest.fixture(scope="module")
def an_sys():
    return make_system(backend="analytic")


@pytest.fixture(scope="module")
def mjx_open_loop(mjx_sys):
    return jax.jit(mjx_sys.open_loop)


@pytest.fixture(scope="module")
def mjx_segment(mjx_sys):
    return jax.jit(mjx_sys.run_segment)


@pytest.fixture(scope="module")
def mjx_segment_batched(mjx_sys):
    return jax.jit(jax.vmap(mjx_sys.run_segment))


def _state(sys_, rotor_speed=None):
    s = sys_.init_state(NOM, ELLIPSE, KEY)
    if rotor_speed is not None:
        s = s._replace(rotor_speeds=jnp.full((4,), rotor_speed, jnp.float32))
    return s


# ----------------------------------------------------------------------------- plant truths
def test_hover_speed_balances_weight(mjx_sys, mjx_open_loop):
    theta = jnp.array([0.05, 3e-5, 3e-5, 5e-5, 6e-8], jnp.float32)
    w_h = math.sqrt(0.05 * G / (4 * 6e-8))
    assert float(QP.hover_speed(0.05, 6e-8)) == pytest.approx(w_h, rel=1e-6)
    n = 100  # 1 s
    zs = []
    for scale in (0.99, 1.0, 1.01):
        w = w_h * scale
        s, (pos, vel, _) = mjx_open_loop(theta, _state(mjx_sys, w), jnp.full((n, 4), w, jnp.float32))
        zs.append(float(pos[-1, 2]))
        if scale == 1.0:
            assert np.max(np.abs(np.asarray(pos))) < 1e-4  # stays put
            assert np.max(np.abs(np.asarray(vel))) < 1e-4
    # thrust ~ w^2: 1% speed change -> ~2% g net acceleration, z = a t^2 / 2 at t = 1 s
    assert zs[0] == pytest.approx(-0.5 * G * (1 - 0.99**2), rel=0.02)
    assert zs[2] == pytest.approx(0.5 * G * (1.01**2 - 1), rel=0.02)


def test_free_fall(mjx_sys, mjx_open_loop):
    n = 100
    s, (pos, vel, _) = mjx_open_loop(NOM, _state(mjx_sys, 0.0), jnp.zeros((n, 4), jnp.float32))
    t = 0.01 * np.arange(1, n + 1)
    np.testing.assert_allclose(np.asarray(pos[:, 2]), -0.5 * G * t**2, atol=1e-4, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(vel[:, 2]), -G * t, atol=1e-4, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(pos[:, :2]), 0.0, atol=1e-6)


def test_motor_step_response(mjx_sys, mjx_open_loop):
    n = 100
    w_c = 2000.0
    _, (_, _, w) = mjx_open_loop(NOM, _state(mjx_sys, 0.0), jnp.full((n, 4), w_c, jnp.float32))
    t = 0.01 * np.arange(1, n + 1)
    np.testing.assert_allclose(np.asarray(w), w_c * (1 - np.exp(-t / 0.005))[:, None] * np.ones(4), rtol=1e-4, atol=1e-2)


def test_motor_substep_mean_thrust_matches_quadrature():
    w0, wc, h = 300.0, 2100.0, 0.005
    w1, mw2 = RB.motor_substep(jnp.float32(w0), jnp.float32(wc), h)
    tt = np.linspace(0.0, h, 20001)
    w = wc + (w0 - wc) * np.exp(-tt / 0.005)
    assert float(w1) == pytest.approx(w[-1], rel=1e-5)
    assert float(mw2) == pytest.approx(np.trapezoid(w**2, tt) / h, rel=1e-4)


def test_rotor_speeds_clipped(mjx_sys, mjx_open_loop):
    _, (_, _, w) = mjx_open_loop(NOM, _state(mjx_sys, 0.0), jnp.full((100, 4), 9000.0, jnp.float32))
    assert float(jnp.max(w)) <= 2500.0 + 1e-3


# ----------------------------------------------------------------------------- closed loop
def test_nominal_tracking_ellipse(mjx_sys, mjx_segment):
    seg1 = mjx_segment(NOM, jnp.array(mjx_sys.nominal_gains), ELLIPSE, _state(mjx_sys), KEY)
    seg2 = mjx_segment(NOM, jnp.array(mjx_sys.nominal_gains), ELLIPSE, seg1.state, KEY)
    e1, e2 = float(seg1.metrics[0]), float(seg2.metrics[0])
    print(f"nominal 1 m / 0.3 Hz ellipse: mean position error {e1:.4f} m (first 4 s from origin), {e2:.4f} m (next 4 s)")
    # rotorpy (tau_m 0.005, aero off, same start) gives 0.3156 m for the first 4 s
    assert 0.2 < e1 < 0.45
    assert e2 < 0.15  # converged onto the ellipse
    assert not bool(seg1.crashed) and not bool(seg2.crashed)
    assert float(seg2.state.t) == pytest.approx(8.0, abs=1e-4)  # reset-free clock
    m = np.asarray(seg2.metrics)
    assert m.shape == (5,) and np.all(np.isfinite(m)) and np.all(m >= 0) and m[4] == 1.0
    assert 0.2 < m[3] < 0.5  # mean |thrust| near m g = 0.294 N


def test_history_is_last_rows_of_log(an_sys):
    st = _state(an_sys)
    seg = an_sys.run_segment(NOM, jnp.array(an_sys.nominal_gains), ELLIPSE, st, KEY)
    _, log = an_sys.rollout(NOM, jnp.array(an_sys.nominal_gains), ELLIPSE, st, KEY, 400)
    h = np.asarray(seg.context.history)
    assert h.shape == (25, 9) and seg.context.task.shape == (0,)
    np.testing.assert_allclose(h, np.asarray(log.row[-25:]), atol=1e-6)
    np.testing.assert_allclose(h[:, 0:3], np.asarray(log.pos[-25:] - log.ref_pos[-25:]), atol=1e-6)  # position ERROR
    np.testing.assert_allclose(np.asarray(seg.metrics[:4]), np.asarray(log.metric.mean(0)), rtol=1e-5)


def test_vmap_matches_single_and_crash_flags(mjx_sys, mjx_segment, mjx_segment_batched):
    thetas = jnp.array(
        [
            NOMINAL,
            [0.05, 3e-5, 4e-5, 6e-5, 6e-8],
            [0.1, 1e-4, 1e-4, 1e-4, 1e-8],  # max thrust 0.25 N < m g: falls
            [0.03, 1e-6, 1e-6, 1e-6, 2.3e-8],  # tiny inertia vs nominal-inertia attitude gains: diverges
        ],
        jnp.float32,
    )
    n = thetas.shape[0]
    gains = jnp.broadcast_to(jnp.array(mjx_sys.nominal_gains), (n, 8))
    tasks = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, 3)), ELLIPSE)
    keys = jax.random.split(KEY, n)
    states = jax.vmap(mjx_sys.init_state)(thetas, tasks, keys)
    out = mjx_segment_batched(thetas, gains, tasks, states, keys)
    for i in range(2):
        one = mjx_segment(thetas[i], gains[i], jax.tree.map(lambda x: x[i], tasks), jax.tree.map(lambda x: x[i], states), keys[i])
        np.testing.assert_allclose(np.asarray(out.metrics[i]), np.asarray(one.metrics), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(np.asarray(out.context.history[i]), np.asarray(one.context.history), rtol=1e-4, atol=1e-5)
    assert np.asarray(out.crashed).tolist() == [False, False, True, True]
    assert np.all(np.isfinite(np.asarray(out.metrics)))
    assert np.all(np.isfinite(np.asarray(out.context.history)))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(out.state))
    # a crashed robot stays crashed (sticky) and stays finite in the next segment
    out2 = mjx_segment_batched(thetas, gains, tasks, out.state, keys)
    assert np.asarray(out2.crashed).tolist() == [False, False, True, True]
    assert np.all(np.isfinite(np.asarray(out2.metrics)))
    # survived = 1 - crashed; an interval flown entirely after a crash is charged the worst case
    k = mjx_sys.survival_metric
    np.testing.assert_array_equal(np.asarray(out.metrics[:, k]), [1.0, 1.0, 0.0, 0.0])
    worst = [mjx_sys.crash_pos_error, np.pi, np.pi / 2, 4 * 2.3e-8 * 2500.0**2, 0.0]
    np.testing.assert_allclose(np.asarray(out2.metrics[2:]), [worst, worst], rtol=1e-5)


def test_analytic_matches_mjx_closed_loop(mjx_sys, an_sys, mjx_segment):
    theta = jnp.array([0.05, 3e-5, 4e-5, 6e-5, 6e-8], jnp.float32)
    task = jax.tree.map(lambda x: x[0], fixed_test_tasks())
    gains = jnp.array([8.0, 5.0, 20.0, 4.0, 7.0, 10.0, 400.0, 40.0])
    s_m = mjx_segment(theta, gains, task, _state(mjx_sys), KEY)
    s_a = jax.jit(an_sys.run_segment)(theta, gains, task, _state(an_sys), KEY)
    dp = float(jnp.max(jnp.abs(s_m.state.body.pos - s_a.state.body.pos)))
    print(f"MJX vs analytic after 4 s closed loop: max |dpos| {dp:.2e} m")
    assert dp < 1e-3
    np.testing.assert_allclose(np.asarray(s_m.metrics), np.asarray(s_a.metrics), rtol=2e-3, atol=1e-4)
    np.testing.assert_allclose(np.asarray(s_m.context.history), np.asarray(s_a.context.history), atol=2e-3)


def test_physics_step_convergence():
    """dt 0.01 (default, one RK4 step per control step) vs 0.0025 on a non-nominal robot."""
    theta = jnp.array([0.05, 3e-5, 4e-5, 6e-5, 6e-8], jnp.float32)
    out = {}
    for dt in (0.01, 0.0025):
        s = make_system(backend="analytic", dt=dt)
        out[dt] = jax.jit(s.run_segment)(theta, jnp.array(s.nominal_gains), ELLIPSE, _state(s), KEY)
    dp = float(jnp.max(jnp.abs(out[0.01].state.body.pos - out[0.0025].state.body.pos)))
    assert dp < 2e-3
    np.testing.assert_allclose(np.asarray(out[0.01].metrics), np.asarray(out[0.0025].metrics), rtol=1e-2)


# ----------------------------------------------------------------------------- L1 variant
def test_l1_estimates_world_frame_disturbance():
    """True k_eta = 2x nominal: in hover the real thrust is twice the commanded (nominal-model)
    thrust, so the disturbance seen by the nominal model is +m g / 2 along world +z."""
    sys_ = make_system(controller="l1", backend="analytic")
    theta = jnp.array([0.03, 1.43e-5, 1.43e-5, 2.89e-5, 4.6e-8], jnp.float32)
    task = make_task([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    st = sys_.init_state(theta, task, KEY)
    # yaw the body by 90 deg so that a body-frame/world-frame mix-up would show in x/y
    st = st._replace(body=st.body._replace(quat=jnp.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], jnp.float32)))
    seg = jax.jit(sys_.run_segment)(theta, jnp.array(sys_.nominal_gains), task, st, KEY)
    d = np.asarray(seg.state.l1.d_hat)
    assert d[2] == pytest.approx(0.03 * G / 2, rel=0.05)
    assert np.all(np.abs(d[:2]) < 0.01 * 0.03 * G)
    assert float(seg.metrics[0]) < 0.2


def test_l1_improves_mismatched_robot_and_carries_state():
    theta = jnp.array([0.06, 1e-4, 2e-4, 3e-4, 1e-7], jnp.float32)
    errs = {}
    for ctrl in ("se3", "l1"):
        sys_ = make_system(controller=ctrl, backend="analytic")
        f = jax.jit(sys_.run_segment)
        g = jnp.array(sys_.nominal_gains)
        s1 = f(theta, g, ELLIPSE, sys_.init_state(theta, ELLIPSE, KEY), KEY)
        s2 = f(theta, g, ELLIPSE, s1.state, KEY)
        errs[ctrl] = float(s2.metrics[0])
        if ctrl == "l1":
            # the estimate survives the segment boundary and is used: resetting it changes the run
            assert float(jnp.linalg.norm(s1.state.l1.d_hat)) > 1e-3
            reset = s1.state._replace(l1=s1.state.l1._replace(d_hat=jnp.zeros(3)))
            s2r = f(theta, g, ELLIPSE, reset, KEY)
            assert float(s2r.context.history[0, 0]) != float(s2.context.history[0, 0]) or float(s2r.metrics[0]) != float(s2.metrics[0])
    print(f"mismatched robot, 2nd segment mean position error: se3 {errs['se3']:.3f} m, l1 {errs['l1']:.3f} m")
    assert errs["l1"] < 0.5 * errs["se3"]


# ----------------------------------------------------------------------------- system plumbing
def test_system_description_and_registry():
    from sims import get_system

    s = get_system("quadrotor")
    # the registry adds the fixed reporting normaliser to the module's system
    assert s.name == "quadrotor" and s.normaliser is not None
    assert hash(dataclasses.replace(s, normaliser=None)) == hash(make_system())
    assert s.n_gains == 8 and s.gains.dim == 8 and len(s.nominal_gains) == 8
    assert s.gains.contains(np.array(s.nominal_gains))
    assert s.metric_names == ("position_error", "yaw_error", "pitch_roll", "thrust", "survived")
    assert all(s.invert_metrics[:4]) and not s.invert_metrics[s.survival_metric]
    assert s.cost_weights == (0.5, 0.1, 0.3, 0.1, 0.0)
    assert s.history_length == 25 and s.history_dim == 9 and s.task_dim == 0
    assert get_system("quadrotor", controller="l1").controller == "l1"
    with pytest.raises(ValueError):
        make_system(controller="pid")
    with pytest.raises(ValueError):
        make_system(dt=0.003)


def test_samplers_reject_unflyable():
    s = make_system(backend="analytic")
    k1, k2, k3 = jax.random.split(KEY, 3)
    tr = np.asarray(s.params.sample_train(k1, (2000,)))
    assert tr.shape == (2000, 5) and np.all(can_hover(tr)) and np.all(s.params.train.contains(tr))
    ood = np.asarray(s.params.sample_ood(k2, (2000,)))
    assert np.all(can_hover(ood)) and np.all(s.params.full.contains(ood))
    assert not np.any(s.params.train.contains(ood))
    raw = np.asarray(jax.random.uniform(k3, (2000, 5), minval=jnp.array(QP.TRAIN_BOX.low), maxval=jnp.array(QP.TRAIN_BOX.high)))
    assert not np.all(can_hover(raw))  # the rule does reject something in this box
    t = jax.vmap(s.sample_task)(jax.random.split(k3, 1000))
    assert np.all((np.asarray(t.radius) >= 0.5) & (np.asarray(t.radius) < 2.5))
    assert np.all((np.asarray(t.freq) >= 0) & (np.asarray(t.freq) < 0.7))


def test_reference_derivatives():
    task = make_task([0.3, -0.2, 1.0], [1.5, 0.7, 2.0], [0.2, 0.45, 0.1])
    from sims.quadrotor.trajectory import reference

    t, h = 1.234, 1e-3
    r = reference(task, t)
    num_v = (np.asarray(reference(task, t + h).pos, np.float64) - np.asarray(reference(task, t - h).pos)) / (2 * h)
    num_a = (np.asarray(reference(task, t + h).vel, np.float64) - np.asarray(reference(task, t - h).vel)) / (2 * h)
    np.testing.assert_allclose(np.asarray(r.vel), num_v, rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(np.asarray(r.acc), num_a, rtol=2e-3, atol=2e-3)
    r0 = reference(task, 0.0)
    np.testing.assert_allclose(np.asarray(r0.pos), [0.3 + 1.5, -0.2, 1.0], atol=1e-6)


# ----------------------------------------------------------------------------- rotorpy (optional)
@pytest.mark.parametrize("aero", [False, True])
def test_matches_rotorpy_closed_loop(aero):
    pytest.importorskip("rotorpy")
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.trajectories.circular_traj import ThreeDCircularTraj
    from rotorpy.vehicles.crazyflie_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor

    qp = copy.deepcopy(quad_params)
    # paper-era settings: tau_m 0.005, no noise; aero coefficients set to ours
    qp.update(tau_m=0.005, motor_noise_std=0.0, c_Dx=QP.C_DRAG[0], c_Dy=QP.C_DRAG[1], c_Dz=QP.C_DRAG[2],
              k_d=QP.K_D, k_z=QP.K_Z, k_h=0.0, k_flap=0.0)
    truth = copy.deepcopy(qp)
    theta = (0.04, 2e-5, 2.5e-5, 4e-5, 3e-8)
    truth.update(mass=theta[0], Ixx=theta[1], Iyy=theta[2], Izz=theta[3], k_eta=theta[4])
    g = np.array([7.0, 6.0, 14.0, 5.0, 6.5, 12.0, 500.0, 45.0])
    ctrl = SE3Control(qp)  # nominal parameters
    ctrl.kp_pos, ctrl.kd_pos, ctrl.kp_att, ctrl.kd_att = g[:3], g[3:6], g[6], g[7]
    veh = Multirotor(truth, aero=aero)
    traj = ThreeDCircularTraj(center=np.zeros(3), radius=np.ones(3), freq=np.full(3, 0.3))
    state = {k: np.array(v, float) for k, v in copy.deepcopy(veh.initial_state).items()}
    xs = []
    for i in range(400):
        t = 0.01 * i
        xs.append(state["x"].copy())
        state = veh.step(state, ctrl.update(t, state, traj.update(t)), 0.01)
    xs = np.array(xs)
    sys_ = make_system(backend="analytic", aero=aero)
    th = jnp.array(theta, jnp.float32)
    _, log = jax.jit(lambda s: sys_.rollout(th, jnp.array(g, jnp.float32), ELLIPSE, s, KEY, 400))(sys_.init_state(th, ELLIPSE, KEY))
    rmse = float(np.sqrt(np.mean(np.sum((np.asarray(log.pos) - xs) ** 2, axis=1))))
    print(f"rotorpy 3.0.0 vs ours (analytic, tau_m 0.005, aero {aero}), 4 s ellipse: position RMSE {rmse:.2e} m")
    assert rmse < 2e-3


def test_motor_noise_uses_key():
    s = make_system(backend="analytic", motor_noise_std=100.0)
    f = jax.jit(s.run_segment)
    st = _state(s)
    a = f(NOM, jnp.array(s.nominal_gains), ELLIPSE, st, jax.random.PRNGKey(1))
    b = f(NOM, jnp.array(s.nominal_gains), ELLIPSE, st, jax.random.PRNGKey(1))
    c = f(NOM, jnp.array(s.nominal_gains), ELLIPSE, st, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(np.asarray(a.metrics), np.asarray(b.metrics))
    assert not np.allclose(np.asarray(a.metrics), np.asarray(c.metrics))
    assert np.all(np.isfinite(np.asarray(c.metrics))) and not bool(c.crashed)
