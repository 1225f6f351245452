"""A Go1-class quadruped written from published dimensions, and its MuJoCo MJX (pure-JAX) plant.

Primitive geometry only.  The four sphere feet are the only geoms that collide (with a plane);
trunk, hips, thighs and calves are visual capsules/boxes with contype = conaffinity = 0.
Joint order (MuJoCo convention, also the actuator order): FR, FL, RR, RL x (hip, thigh, calf).
Actuators are plain ``motor``s (ctrl = joint torque, Nm); the joint PD law is computed in JAX by
the system, once per physics step, so motor strength and torque limits are explicit.

Per-robot physics (vmap over robots batches exactly these ``mjx.Model`` fields):
  * ``body_mass[trunk]`` = nominal trunk mass + payload (point mass at the trunk CoM);
  * ``geom_friction[:, 0]`` of the floor and of the feet = mu (MuJoCo combines by max, so the
    contact friction is exactly mu);
  * ``geom_solref`` of floor and feet = direct (-stiffness, -damping) with a fixed contact natural
    frequency and a damping ratio derived from the restitution coefficient (see ``contact_solref``).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from occam_jax.system import named
from sims.constants import cached_constant

# --------------------------------------------------------------------------- dimensions
LEG_NAMES = ("FR", "FL", "RR", "RL")
SIDE = np.array([-1.0, 1.0, -1.0, 1.0])  # +1 = left leg (y > 0)
FRONT = np.array([1.0, 1.0, -1.0, -1.0])
HIP_X = 0.1881  # trunk CoM -> hip (abduction) joint, m
HIP_Y = 0.04675
HIP_OFFSET = 0.08  # hip joint -> thigh joint, lateral, m
THIGH_LEN = 0.213
CALF_LEN = 0.213
FOOT_RADIUS = 0.02
TRUNK_MASS = 5.204
HIP_MASS = 0.68
THIGH_MASS = 1.009
CALF_MASS = 0.196  # includes the foot
TRUNK_COM_X = 0.0223  # trunk CoM ahead of the trunk origin (published Go1 value; centres the whole-body CoM)
TOTAL_MASS = TRUNK_MASS + 4 * (HIP_MASS + THIGH_MASS + CALF_MASS)  # 12.744 kg
TORQUE_LIMIT = np.array([23.7, 23.7, 35.55] * 4, np.float32)  # Nm (Menagerie Go1)
ARMATURE = 0.01  # reflected rotor inertia per joint, kg m^2

# hip joint positions in the trunk frame, (4, 3)
HIP_POS = np.stack([FRONT * HIP_X, SIDE * HIP_Y, np.zeros(4)], axis=1)

# standing pose (walk-these-ways defaults): hip +-0.1, thigh 0.8 front / 1.0 rear, calf -1.5
DEFAULT_Q = np.array([-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5], np.float32)

TRUNK_BODY = 1  # body id of the trunk (0 is the world)
FLOOR_GEOM = 0  # geom id of the floor plane

# contact model: natural frequency of the penetration spring (1/s) and its mass-normalised form
CONTACT_OMEGA = 50.0  # = MuJoCo's default (timeconst 0.02, dampratio 1)


def restitution_to_dampratio(e):
    """Damping ratio zeta of a linear spring-damper whose bounce has restitution ``e``:
    e = exp(-zeta pi / sqrt(1 - zeta^2))  <=>  zeta = -ln e / sqrt(pi^2 + ln^2 e)."""
    le = jnp.log(jnp.clip(e, 1e-4, 0.999))
    return -le / jnp.sqrt(math.pi**2 + le**2)


def contact_solref(restitution):
    """Direct-form MuJoCo solref (-k, -b) for one restitution value: k = omega^2, b = 2 zeta omega."""
    zeta = restitution_to_dampratio(restitution)
    return jnp.stack([-jnp.full_like(zeta, CONTACT_OMEGA**2), -2.0 * zeta * CONTACT_OMEGA])


def standing_height(q=DEFAULT_Q) -> float:
    """Trunk CoM height with the feet just touching the ground in joint pose ``q``."""
    q = np.asarray(q).reshape(4, 3)
    z = [-(THIGH_LEN * np.cos(q1) + CALF_LEN * np.cos(q1 + q2)) * np.cos(q0) for q0, q1, q2 in q]
    return float(-np.mean(z) + FOOT_RADIUS)


# --------------------------------------------------------------------------- MJCF
def _leg_xml(i: int) -> str:
    n, s = LEG_NAMES[i], SIDE[i]
    hx, hy = FRONT[i] * HIP_X, s * HIP_Y
    return f"""
      <body name="{n}_hip" pos="{hx} {hy} 0">
        <inertial pos="0 {s * 0.01} 0" mass="{HIP_MASS}" diaginertia="0.0005 0.0008 0.0005"/>
        <joint name="{n}_hip_joint" axis="1 0 0"/>
        <geom type="capsule" fromto="0 0 0 0 {s * 0.05} 0" size="0.04" class="visual"/>
        <body name="{n}_thigh" pos="0 {s * HIP_OFFSET} 0">
          <inertial pos="0 0 -0.03" mass="{THIGH_MASS}" diaginertia="0.0055 0.0054 0.0010"/>
          <joint name="{n}_thigh_joint" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0 0 {-THIGH_LEN}" size="0.02" class="visual"/>
          <body name="{n}_calf" pos="0 0 {-THIGH_LEN}">
            <inertial pos="0 0 -0.1" mass="{CALF_MASS}" diaginertia="0.0015 0.0015 0.00005"/>
            <joint name="{n}_calf_joint" axis="0 1 0"/>
            <geom type="capsule" fromto="0 0 0 0 0 {-CALF_LEN + FOOT_RADIUS}" size="0.012" class="visual"/>
            <geom name="{n}_foot" type="sphere" size="{FOOT_RADIUS}" pos="0 0 {-CALF_LEN}" class="foot"/>
          </body>
        </body>
      </body>"""


def mjcf(dt: float = 0.005, iterations: int = 1, ls_iterations: int = 5) -> str:
    legs = "".join(_leg_xml(i) for i in range(4))
    motors = "\n".join(
        f'    <motor name="{n}_{j}" joint="{n}_{j}_joint" gear="1"/>' for n in LEG_NAMES for j in ("hip", "thigh", "calf")
    )
    z0 = standing_height()
    return f"""
<mujoco model="go1_class">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="{dt}" integrator="Euler" cone="pyramidal" solver="Newton"
          iterations="{iterations}" ls_iterations="{ls_iterations}">
    <flag eulerdamp="disable" frictionloss="disable" limit="disable" equality="disable"/>
  </option>
  <default>
    <joint armature="{ARMATURE}" damping="0"/>
    <geom contype="0" conaffinity="0" density="0"/>
    <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="foot"><geom contype="1" conaffinity="1" condim="3" friction="1 0.005 0.0001"
                                solref="-2500 -100" priority="0"/></default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="1" condim="3"
          friction="1 0.005 0.0001" solref="-2500 -100"/>
    <body name="trunk" pos="0 0 {z0:.4f}">
      <freejoint name="root"/>
      <inertial pos="{TRUNK_COM_X} 0 0" mass="{TRUNK_MASS}" diaginertia="0.0168 0.0630 0.0717"/>
      <geom type="box" size="0.1881 0.04675 0.057" class="visual"/>{legs}
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=None)
def mj_model(dt: float = 0.005, iterations: int = 1, ls_iterations: int = 5) -> mujoco.MjModel:
    m = mujoco.MjModel.from_xml_string(mjcf(dt, iterations, ls_iterations))
    assert m.nq == 19 and m.nv == 18 and m.nu == 12 and m.ngeom == 2 + 4 * 4
    return m


@functools.lru_cache(maxsize=None)
def foot_geoms(dt: float = 0.005, iterations: int = 1, ls_iterations: int = 5) -> tuple[int, ...]:
    m = mj_model(dt, iterations, ls_iterations)
    return tuple(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{n}_foot") for n in LEG_NAMES)


@cached_constant
def mjx_model(dt: float = 0.005, iterations: int = 1, ls_iterations: int = 5):
    """Cached ``mjx.Model`` (pure-JAX implementation forced)."""
    return mjx.put_model(mj_model(dt, iterations, ls_iterations), impl="jax")


@cached_constant
def mjx_data(dt: float = 0.005, iterations: int = 1, ls_iterations: int = 5):
    return mjx.make_data(mjx_model(dt, iterations, ls_iterations), impl="jax")


class QuadrupedParams(NamedTuple):
    """The randomised physical parameters theta (4,)."""

    payload: jax.Array  # kg added to the trunk
    motor_strength: jax.Array  # scale of every joint's torque limit
    friction: jax.Array  # ground friction coefficient
    restitution: jax.Array  # ground restitution


def robot_model(theta, dt: float = 0.005, iterations: int = 1, ls_iterations: int = 5):
    """The cached model with this robot's payload, friction and restitution.

    theta (4,) = QuadrupedParams as an array; motor strength is applied to the torques by the
    caller.  vmap over ``theta`` batches body_mass, geom_friction and geom_solref only.
    """
    m = mjx_model(dt, iterations, ls_iterations)
    p = named(QuadrupedParams, theta)
    contact = np.array((FLOOR_GEOM,) + foot_geoms(dt, iterations, ls_iterations))
    mass = m.body_mass.at[TRUNK_BODY].set(TRUNK_MASS + p.payload)
    friction = m.geom_friction.at[contact, 0].set(p.friction)
    solref = m.geom_solref.at[contact].set(contact_solref(p.restitution))
    return m.replace(body_mass=mass, geom_friction=friction, geom_solref=solref)
