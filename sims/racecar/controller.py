"""Cone look-ahead PD steering plus gas/brake logic (the CarRacing controller of OCCAM).

gains (6,) = [steer_kp, steer_kd, gas, brake, max_speed, braking_threshold]; the cone is fixed
at height 20 and width 20 (the original never tuned it).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sims.racecar import track as trk

GAIN_NAMES = ("steer_kp", "steer_kd", "gas", "brake", "max_speed", "braking_threshold")
GAIN_LOW = (0.01, 0.01, 0.02, 0.02, 20.0, 0.01)
GAIN_HIGH = (0.5, 0.5, 1.0, 1.0, 200.0, 1.0)
NOMINAL = (0.1, 0.2, 0.1, 0.1, 75.0, 0.4)
CONE_HEIGHT = 20.0
CONE_WIDTH = 20.0
TARGET_WINDOW = 10  # a new target must have index in (prev, prev + 10)
MIN_BRAKE_SPEED = 10.0
BRAKING_RULES = ("curvature", "steer")
CONE_VIEW = slice(trk.LOCATE_BACK, trk.LOCATE_BACK + 21)  # view columns of waypoints idx-1 .. idx+19
CANDIDATES = TARGET_WINDOW - 1  # waypoints target+1 .. target+9


def cone_target(ids, cols, px, py, fx, fy, target, tx, ty):
    """Advance the target; returns (target, tx, ty, lat).

    Among waypoints with index in (target, target + 10) pick the furthest from the car that
    lies inside the cone; if none does, keep the target.  The cone's apex is one unit ahead
    of the car; a waypoint is inside when its distance d along the heading is in
    [0, CONE_HEIGHT] and its distance across is below d / CONE_HEIGHT * CONE_WIDTH.
    ids, cols: the local view (``track.view``) around the car; the candidates are looked up in
    its columns for waypoints idx-1 .. idx+19 (idx = the car's nearest waypoint), which
    holds them all whenever the target is at most 10 waypoints ahead of the car (the cone
    reaches about 8).
    (px, py) hull origin; (fx, fy) unit heading; target () unbounded index with coordinates
    (tx, ty).  lat () is the target's lateral offset in the car frame (left > 0).
    """
    # Only ids in (target, target + TARGET_WINDOW) can be picked: test the CANDIDATES columns
    # from target + 1 on (one small slice, a gather under vmap), with the start clamped into the
    # CONE_VIEW columns.  A clamped start still covers every candidate inside CONE_VIEW, so the
    # candidates are exactly those of the full CONE_VIEW test.
    start = jnp.clip(target + 1 - ids[0], CONE_VIEW.start, CONE_VIEW.stop - CANDIDATES)
    ids = ids[0] + start + jnp.arange(CANDIDATES, dtype=ids.dtype)
    cols = jax.lax.dynamic_slice(cols[: trk.Y + 1], (0, start), (trk.Y + 1, CANDIDATES))
    dx, dy = cols[trk.X] - px, cols[trk.Y] - py
    along = (dx - fx) * fx + (dy - fy) * fy
    across = jnp.abs((dx - fx) * fy - (dy - fy) * fx)
    ok = (ids > target) & (ids < target + TARGET_WINDOW)
    ok &= (along >= 0) & (along <= CONE_HEIGHT) & (across < along / CONE_HEIGHT * CONE_WIDTH)
    d2 = jnp.where(ok, dx * dx + dy * dy, -1.0)
    best = ok & (d2 == jnp.max(d2))
    found = best.any()
    new = jnp.min(jnp.where(best, ids, jnp.iinfo(jnp.int32).max))
    sel = ids == new
    target = jnp.where(found, new, target)
    tx = jnp.where(found, trk.pick(cols[trk.X], sel), tx)
    ty = jnp.where(found, trk.pick(cols[trk.Y], sel), ty)
    return target, tx, ty, target_lateral(tx, ty, px, py, fx, fy)


def target_lateral(tx, ty, px, py, fx, fy) -> jax.Array:
    """Lateral offset of the point (tx, ty) in the car frame (left > 0); right = (fy, -fx)."""
    return -((tx - px) * fy - (ty - py) * fx)


def act(gains, lat, lat_prev, speed, curv, braking: str = "curvature"):
    """(steer_cmd, gas, brake) from the PD law and the gas/brake rule.

    lat, lat_prev () target lateral offsets this and last step; speed () |v|; curv () the
    look-ahead curvature in [0, 1] (``Track.curv_ahead``, turn per waypoint / TURN_RATE).
    braking="curvature" (supp): brake = gain_brake when curv >= threshold and speed >= 10,
    otherwise gas = gain_gas below max_speed.  braking="steer" (original code): brake =
    gain_brake * v / max_speed when |steer| > threshold and speed >= 10; gas = gain_gas when
    below max_speed and |steer| <= threshold.
    """
    kp, kd, k_gas, k_brake, v_max, thresh = (gains[i] for i in range(6))
    steer = jnp.clip(kp * lat + kd * (lat - lat_prev), -1.0, 1.0)
    if braking == "curvature":
        brake_on = (curv >= thresh) & (speed >= MIN_BRAKE_SPEED)
        gas = jnp.where((speed < v_max) & ~brake_on, k_gas, 0.0)
        brake = jnp.where(brake_on, k_brake, 0.0)
    elif braking == "steer":
        sharp = jnp.abs(steer) > thresh
        gas = jnp.where((speed < v_max) & ~sharp, k_gas, 0.0)
        brake = jnp.where(sharp & (speed >= MIN_BRAKE_SPEED), k_brake * speed / v_max, 0.0)
    else:
        raise ValueError(f"unknown braking rule {braking!r}; choose one of {BRAKING_RULES}")
    return steer, gas, brake
