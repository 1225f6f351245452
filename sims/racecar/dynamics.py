"""Top-down car dynamics re-derived from the CarRacing/Box2D car (pure JAX, one car; vmap for many).

The hull (4 polygons, density 1) and the 4 wheel boxes (28 x 54, density 0.1) are lumped into
one rigid body; its mass, centre of mass and yaw inertia are computed here from that geometry
(mass ~ size^2, inertia ~ size^4).  Tyre forces act at the wheel centres; the wheels keep their
own spin ``omega``.  Zero gravity (top-down), semi-implicit Euler at ``DT`` = 1/75 s, like
Box2D's ``world.Step`` (velocities first, then positions, with Box2D's per-step translation and
rotation caps).  Units are the simulator's internal ones.

theta = [size, engine_power, friction_limit]; the wheel inertia is fixed at 1.6 as in the original.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.system import named

DT = 1.0 / 75.0
WHEEL_INERTIA = 1.6  # fixed (4000 * 0.02^2), not scaled with size
TYRE_STIFFNESS = 205000.0  # times size^2
BRAKE_RATE = 15.0  # rad/s removed from omega per step per unit brake
GRASS_FACTOR = 0.6
STEER_LIMIT = 0.4
GAS_RATE = 0.1  # max gas increase per step
MAX_TRANSLATION = 2.0  # Box2D b2_maxTranslation (units per step) -> speed cap 150
MAX_ROTATION = 0.5 * math.pi  # Box2D b2_maxRotation (rad per step)

_HULL = (
    ((-60, 130), (60, 130), (60, 110), (-60, 110)),
    ((-15, 120), (15, 120), (20, 20), (-20, 20)),
    ((25, 20), (50, -10), (50, -40), (20, -90), (-20, -90), (-50, -40), (-50, -10), (-25, 20)),
    ((-50, -120), (50, -120), (50, -90), (-50, -90)),
)
WHEEL_POS = np.array([(-55.0, 80.0), (55.0, 80.0), (-55.0, -82.0), (55.0, -82.0)])  # FL, FR, RL, RR
_WHEEL_HALF = (14.0, 27.0)
WHEEL_RADIUS = 27.0  # times size
FRONT = np.array([1.0, 1.0, 0.0, 0.0])
REAR = 1.0 - FRONT


def _mass_properties():
    """(mass, com (2,), inertia about com) of hull + wheels at size = 1 (density 1 and 0.1)."""
    m_tot, first, second = 0.0, np.zeros(2), 0.0
    for poly in _HULL:
        p = np.asarray(poly, float)
        x, y = p[:, 0], p[:, 1]
        if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) < 0:  # Box2D orders vertices CCW
            p = p[::-1]
        for a, b in zip(p, np.roll(p, -1, axis=0)):  # triangle fan from the origin
            cross = a[0] * b[1] - a[1] * b[0]
            m = 0.5 * cross
            m_tot += m
            first += m * (a + b) / 3.0
            second += cross / 12.0 * (a @ a + a @ b + b @ b)
    wx, wy = _WHEEL_HALF
    mw = 0.1 * 4 * wx * wy
    for c in WHEEL_POS:
        m_tot += mw
        first += mw * c
        second += mw * ((2 * wx) ** 2 + (2 * wy) ** 2) / 12.0 + mw * (c @ c)
    com = first / m_tot
    return m_tot, com, second - m_tot * (com @ com)


MASS0, COM0, INERTIA0 = _mass_properties()  # 18254.8, (0, -4.02), 1.198e8; times size^2, size, size^4


class RaceCarParams(NamedTuple):
    """The randomised physical parameters theta (3,): hull scale, engine power (W), tyre friction limit (N)."""

    size: jax.Array
    engine_power: jax.Array
    friction_limit: jax.Array


class CarParams(NamedTuple):
    """Derived physical constants of one car: scalars, plus the wheel centres relative to the
    centre of mass in the body frame, wx, wy (4,), and com_x, com_y (hull origin -> COM)."""

    mass: jax.Array
    inertia: jax.Array
    com_x: jax.Array
    com_y: jax.Array
    wx: jax.Array
    wy: jax.Array
    wheel_radius: jax.Array
    stiffness: jax.Array
    power: jax.Array
    mu: jax.Array


def car_params(theta) -> CarParams:
    """theta (3,) = RaceCarParams as an array -> CarParams."""
    p = named(RaceCarParams, jnp.asarray(theta, jnp.float32))
    s, power, mu = p.size, p.engine_power, p.friction_limit
    cx, cy = float(COM0[0]) * s, float(COM0[1]) * s
    return CarParams(
        mass=MASS0 * s**2,
        inertia=INERTIA0 * s**4,
        com_x=cx,
        com_y=cy,
        wx=jnp.asarray(WHEEL_POS[:, 0], jnp.float32) * s - cx,
        wy=jnp.asarray(WHEEL_POS[:, 1], jnp.float32) * s - cy,
        wheel_radius=WHEEL_RADIUS * s,
        stiffness=TYRE_STIFFNESS * s**2,
        power=power,
        mu=mu,
    )


class CarState(NamedTuple):
    """Physical state of one car (all () unless noted).

    x, y centre of mass (world); vx, vy its velocity; angle Box2D hull angle (forward =
    (-sin, cos)); ang_vel; omega (4,) wheel spin rad/s [FL, FR, RL, RR]; gas (4,) applied gas
    per wheel (front stay 0); steer front-wheel joint angle (left > 0).
    """

    x: jax.Array
    y: jax.Array
    vx: jax.Array
    vy: jax.Array
    angle: jax.Array
    ang_vel: jax.Array
    omega: jax.Array
    gas: jax.Array
    steer: jax.Array


class StepInfo(NamedTuple):
    """Per-wheel diagnostics of one step, all (4,): skid |F| > 2 mu_eff, slip |F| > mu_eff
    (force saturated), fx, fy applied world force, demand unclipped |F|, mu_eff."""

    skid: jax.Array
    slip: jax.Array
    fx: jax.Array
    fy: jax.Array
    demand: jax.Array
    mu_eff: jax.Array


def _rotate(c, s, bx, by):
    """Body-frame vector(s) -> world frame, as (x, y), for a body at the angle with cos ``c``, sin ``s``."""
    return c * bx - s * by, s * bx + c * by


def forward(angle):
    """Unit heading (fx, fy) = (-sin, cos)."""
    return -jnp.sin(angle), jnp.cos(angle)


def rest_state(cp: CarParams, ox, oy, angle) -> CarState:
    """Car at rest with its hull origin at (ox, oy) and hull angle ``angle``."""
    f32 = jnp.float32
    angle = jnp.asarray(angle, f32)
    dx, dy = _rotate(jnp.cos(angle), jnp.sin(angle), cp.com_x, cp.com_y)
    z, z4 = jnp.zeros((), f32), jnp.zeros(4, f32)
    return CarState(jnp.asarray(ox, f32) + dx, jnp.asarray(oy, f32) + dy, z, z, angle, z, z4, z4, z)


class Trig(NamedTuple):
    """cos and sin of the hull angle (c, s) and of the front wheels' angle (cf, sf), all ()."""

    c: jax.Array
    s: jax.Array
    cf: jax.Array
    sf: jax.Array


def trig(st: CarState) -> Trig:
    """The step's four trigonometric values, computed once (see ``materialize``)."""
    return Trig(*materialize(jnp.cos(st.angle), jnp.sin(st.angle), jnp.cos(st.angle + st.steer),
                             jnp.sin(st.angle + st.steer)))


def hull_origin(cp: CarParams, st: CarState, tr: Trig | None = None):
    """(x, y) of the hull origin (the point the controller and the lateral error use).
    ``tr``: the state's ``trig`` if already computed (same numbers)."""
    c, s = (jnp.cos(st.angle), jnp.sin(st.angle)) if tr is None else (tr.c, tr.s)
    dx, dy = _rotate(c, s, cp.com_x, cp.com_y)
    return st.x - dx, st.y - dy


def heading(tr: Trig):
    """Unit heading (fx, fy) = (-sin, cos) from the state's ``trig`` (same numbers as ``forward``)."""
    return -tr.s, tr.c


def wheel_world(cp: CarParams, st: CarState, tr: Trig | None = None):
    """(x, y), each (4,): wheel centres in the world frame."""
    c, s = (jnp.cos(st.angle), jnp.sin(st.angle)) if tr is None else (tr.c, tr.s)
    dx, dy = _rotate(c, s, cp.wx, cp.wy)
    return st.x + dx, st.y + dy


def speed(st: CarState) -> jax.Array:
    return jnp.sqrt(st.vx**2 + st.vy**2)


def _sum4(x) -> jax.Array:
    """Sum over the 4 wheels in a fixed order.  ``jnp.sum`` would leave the order to XLA, whose
    CPU reduction loop depends on the batch size, so one car's result would depend on how many
    cars are simulated with it (and the chaotic dynamics amplify the last bit)."""
    return ((x[..., 0] + x[..., 1]) + x[..., 2]) + x[..., 3]


def materialize(*xs):
    """The arrays ``xs`` (broadcast to one shape), computed once and stored.

    XLA:CPU fuses an elementwise producer into every fusion that reads it, so a value read by
    several fusions is recomputed in each.  The tyre forces were evaluated in five fusions per
    batched step (the demand, vx, vy, the torque and the wheel spin), each with the
    trigonometry behind them, and the four cos/sin of a step appeared 36 times in its HLO.
    ``optimization_barrier`` does not help: the CPU compiler drops it before fusing.  A
    reduction ends a fusion, so x + 0 summed over a stacked zero is stored once and read back;
    it is exact, up to the sign of a zero."""
    s = jnp.stack(jnp.broadcast_arrays(*xs))
    return tuple(jnp.sum(jnp.stack([s, jnp.zeros_like(s)]), axis=0))


def step(cp: CarParams, st: CarState, steer_cmd, gas_cmd, brake, on_road, tr: Trig | None = None
         ) -> tuple[CarState, StepInfo]:
    """Advance one DT.

    steer_cmd () front-wheel target angle (clipped to +-0.4 by the joint); gas_cmd () in [0, 1],
    applied to the rear wheels with a rise of at most 0.1 per step; brake () >= 0 for all
    wheels (>= 0.9 locks them); on_road (4,) bool per wheel (grass = 0.6 mu otherwise);
    ``tr`` the state's ``trig`` if already computed.
    """
    f32 = jnp.float32
    # control inputs -> actuator state (gas rises slowly, falls at once)
    g = jnp.clip(gas_cmd, 0.0, 1.0)
    gas = jnp.where(REAR > 0, st.gas + jnp.minimum(g - st.gas, GAS_RATE), 0.0).astype(f32)

    c, s, cf, sf = trig(st) if tr is None else tr
    rx, ry = _rotate(c, s, cp.wx, cp.wy)  # (4,) world offsets from COM
    vwx, vwy = st.vx - st.ang_vel * ry, st.vy + st.ang_vel * rx
    front = FRONT > 0
    cpsi, spsi = jnp.where(front, cf, c), jnp.where(front, sf, s)
    # wheel frame: forward (-sin psi, cos psi), side (cos psi, sin psi)
    vf = -spsi * vwx + cpsi * vwy
    vs = cpsi * vwx + spsi * vwy

    # wheel spin: engine power, then brake
    omega = st.omega + DT * cp.power * gas / (WHEEL_INERTIA * (jnp.abs(st.omega) + 5.0))
    dec = jnp.minimum(BRAKE_RATE * brake, jnp.abs(omega))
    omega = jnp.where(brake >= 0.9, 0.0, jnp.where(brake > 0, omega - jnp.sign(omega) * dec, omega))

    # friction-limited tyre force
    mu_eff = cp.mu * jnp.where(on_road, 1.0, GRASS_FACTOR)
    f_f = (omega * cp.wheel_radius - vf) * cp.stiffness
    f_p = -vs * cp.stiffness
    f_f, f_p = materialize(f_f, f_p)  # read by the demand, the vx, vy, torque and spin updates
    demand = jnp.sqrt(f_f**2 + f_p**2)
    scale = jnp.where(demand > mu_eff, mu_eff / jnp.maximum(demand, 1e-12), 1.0)
    f_f, f_p = f_f * scale, f_p * scale
    fx = f_p * cpsi - f_f * spsi
    fy = f_p * spsi + f_f * cpsi
    omega = omega - DT * f_f * cp.wheel_radius / WHEEL_INERTIA

    # rigid body, semi-implicit Euler with Box2D's per-step caps
    torque = _sum4(rx * fy - ry * fx)
    vx = st.vx + DT * _sum4(fx) / cp.mass
    vy = st.vy + DT * _sum4(fy) / cp.mass
    ang_vel = st.ang_vel + DT * torque / cp.inertia
    v = jnp.sqrt(vx**2 + vy**2)
    cap = jnp.minimum(1.0, MAX_TRANSLATION / jnp.maximum(v * DT, 1e-12))
    vx, vy = vx * cap, vy * cap
    ang_vel = jnp.clip(ang_vel, -MAX_ROTATION / DT, MAX_ROTATION / DT)

    # steering servo: speed sign(err) * min(50 |err|, 3), joint limit +-0.4
    err = jnp.clip(steer_cmd, -1.0, 1.0) - st.steer
    steer = jnp.clip(st.steer + DT * jnp.sign(err) * jnp.minimum(50.0 * jnp.abs(err), 3.0), -STEER_LIMIT, STEER_LIMIT)

    new = CarState(st.x + DT * vx, st.y + DT * vy, vx, vy, st.angle + DT * ang_vel, ang_vel,
                   omega.astype(f32), gas, steer)
    info = StepInfo(demand > 2.0 * mu_eff, demand > mu_eff, fx, fy, demand, mu_eff)
    return new, info
