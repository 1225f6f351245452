"""MJCF Crazyflie model and the MuJoCo MJX (pure-JAX implementation) plant step.

One free body, no geoms (so no contacts), five ``motor`` actuators: four rotor thrusts
along each hub site's z axis (ctrl = thrust in N; the site offset makes roll/pitch torque)
and one yaw torque about the body z axis at the CoM (ctrl = N m).  The actuators act in the
body frame and are re-evaluated at every RK4 stage.  Optional aerodynamic forces go in
``xfrc_applied`` (world frame, held over one physics step).  The mass matrix is factorised by
MJX's sparse (tree) routine in plain JAX ops (``jacobian="sparse"``): on a CPU the dense default
makes a LAPACK Cholesky and two triangular solves per robot at every RK4 stage, which made the
step about twice as slow.
"""
from __future__ import annotations

import functools

import jax.numpy as jnp
import mujoco
from mujoco import mjx

from occam_jax.system import named

from . import params as quad_params
from ..constants import cached_constant
from ..geometry import quat_to_rot
from .rigid_body import Body

_BODY = 1  # body id of the quadrotor (0 is the world)


def mjcf(dt: float = 0.01, integrator: str = "RK4") -> str:
    """The MJCF text.  Mass/inertia in the XML are placeholders: the simulator overwrites
    ``body_mass``/``body_inertia`` per robot (the nominal Crazyflie inertia violates the
    triangle inequality that MuJoCo's compiler checks, so it cannot be written here)."""
    sites = "\n".join(
        f'      <site name="rotor{i}" pos="{x:.9f} {y:.9f} 0" size="0.005"/>'
        for i, (x, y, _) in enumerate(quad_params.ROTOR_POS)
    )
    motors = "\n".join(
        f'    <motor name="thrust{i}" site="rotor{i}" gear="0 0 1 0 0 0"/>' for i in range(4)
    )
    return f"""
<mujoco model="crazyflie">
  <compiler autolimits="true" inertiafromgeom="false"/>
  <option timestep="{dt}" integrator="{integrator}" jacobian="sparse" gravity="0 0 {-quad_params.GRAVITY}">
    <flag contact="disable" constraint="disable" eulerdamp="disable" spring="disable" damper="disable"
          frictionloss="disable" limit="disable" equality="disable" warmstart="disable"/>
  </option>
  <worldbody>
    <body name="quad" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{quad_params.NOMINAL[0]}" diaginertia="2e-5 2e-5 3e-5"/>
{sites}
      <site name="com" pos="0 0 0" size="0.005"/>
    </body>
  </worldbody>
  <actuator>
{motors}
    <motor name="yaw" site="com" gear="0 0 0 0 0 1"/>
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=None)
def mj_model(dt: float = 0.01) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(mjcf(dt))


@cached_constant
def mjx_model(dt: float = 0.01):
    """Cached ``mjx.Model`` (JAX implementation, forced so that CPU never picks another)."""
    return mjx.put_model(mj_model(dt), impl="jax")


@cached_constant
def mjx_data(dt: float = 0.01):
    return mjx.make_data(mjx_model(dt), impl="jax")


def robot_model(theta, dt: float = 0.01):
    """The cached model with this robot's mass and principal inertia; vmap over ``theta`` (5,)
    batches exactly the ``body_mass`` and ``body_inertia`` fields."""
    m = mjx_model(dt)
    p = named(quad_params.QuadrotorParams, theta)
    return m.replace(
        body_mass=m.body_mass.at[_BODY].set(p.mass),
        body_inertia=m.body_inertia.at[_BODY].set(p.inertia),
    )


def mjx_step(model, body: Body, thrusts, yaw_torque, aero_force_b=None, aero_moment_b=None, dt: float = 0.01):
    """One MJX physics step (RK4, length ``dt``) from ``body`` under held actuator inputs.

    thrusts (4,) N along the body z axis at each hub; yaw_torque () N m; optional body-frame
    aero force/moment (3,) held constant (applied through ``xfrc_applied`` in the world frame).
    """
    d = mjx_data(dt)
    qpos = jnp.concatenate([body.pos, body.quat])
    qvel = jnp.concatenate([body.vel, body.omega])
    ctrl = jnp.concatenate([thrusts, yaw_torque[None]])
    d = d.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
    if aero_force_b is not None:
        R = quat_to_rot(body.quat)
        xfrc = jnp.zeros((2, 6), qpos.dtype).at[_BODY].set(jnp.concatenate([R @ aero_force_b, R @ aero_moment_b]))
        d = d.replace(xfrc_applied=xfrc)
    d = mjx.step(model, d)
    q = d.qpos[3:7]
    return Body(pos=d.qpos[:3], quat=q / jnp.linalg.norm(q), vel=d.qvel[:3], omega=d.qvel[3:6])
