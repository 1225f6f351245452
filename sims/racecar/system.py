"""The race car as an OCCAM System: one adaptation interval = 75 waypoints of driving.

Tasks are :class:`sims.racecar.track.Track` pytrees (one track each, fixed shapes), so a batch of
tasks is the same pytree with a leading axis and ``jax.vmap`` maps over cars, gains and tracks.
The track bank is not a field of the (hashable) system: ``task_bank()`` builds it from
``bank_start``/``bank_size`` on first use and caches it.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.system import Box, Context, ParamSpace, Segment, System
from sims.racecar import controller as ctl
from sims.racecar import dynamics as dyn
from sims.racecar import track as trk

PARAM_NAMES = dyn.RaceCarParams._fields
TRAIN_BOX = Box((0.01, 2.5e4, 250.0), (0.03, 4.5e4, 450.0))
FULL_BOX = Box((0.005, 2.0e4, 200.0), (0.04, 5.0e4, 500.0))
NOMINAL_PARAMS = (0.02, 4.0e4, 400.0)
HISTORY_NAMES = ("speed", "yaw_rate", "lateral_error", "steer", "gas", "brake")
TASK_DS = 3
TEST_TRACK_SEEDS = (10001, 10002, 10003, 10004, 10005, 10006)
# "any_step": a segment crashes at the first step with |centreline error| >= crash_distance, or when
# it is not finished within max_steps.  "final" (the original code): the car drives on wherever it
# is, and the segment crashes only when it is not finished within max_steps and the controller's
# last lateral target offset is >= crash_distance.
CRASH_RULES = ("any_step", "final")


class SimState(NamedTuple):
    """Reset-free simulator state of one car.

    car: dynamics.CarState; idx () int32 nearest waypoint, unbounded (counts laps);
    hist (6, H) ring buffer of the last H logged rows, feature-major (column steps % H is
    written next); steps () int32 rows logged so far.
    """

    car: dyn.CarState
    idx: jax.Array
    hist: jax.Array
    steps: jax.Array


def _history(st: SimState) -> jax.Array:
    """(H, 6) the ring buffer in time order (oldest first; zeros first if fewer than H steps)."""
    h = st.hist.shape[1]
    return jnp.roll(st.hist, -jnp.mod(st.steps, h), axis=1).T


class SegmentCarry(NamedTuple):
    """The loop state of one segment: sim, controller memory (target, tx, ty, lat), steps k,
    metric sums (3 scalars), crash flag, and the start waypoint."""

    sim: SimState
    ctrl: tuple
    k: jax.Array
    sums: tuple
    hit: jax.Array
    start: jax.Array


POOL_LANES = {"cpu": 512}  # cars driving at once in run_points, per backend (default: GPU_POOL_LANES)
GPU_POOL_LANES = 16384
POOL_BLOCK = 32  # steps between lane refills in run_points


@dataclasses.dataclass(frozen=True)
class RaceCar(System):
    """2-D race car (CarRacing physics, re-derived) with the cone-following PD controller.

    Options: ``braking`` "curvature" (supp rule, default) or "steer" (original code);
    ``bank_start``/``bank_size`` the seeds of the training-track bank (seeds start .. start+size-1);
    ``segment_length`` waypoints per interval; ``max_steps`` step cap per interval;
    ``crash_distance`` |lateral error| that counts as a crash; ``crash_rule`` "any_step" (default)
    or "final" (original code; ``CRASH_RULES``); ``slip_metric`` "skid"
    (|F| > 2 mu_eff on any wheel, as the original) or "slip" (|F| > mu_eff, saturated).
    """

    name: str = "racecar"
    params: ParamSpace = ParamSpace(PARAM_NAMES, TRAIN_BOX, FULL_BOX)
    gain_names: tuple[str, ...] = ctl.GAIN_NAMES
    gains: Box = Box(ctl.GAIN_LOW, ctl.GAIN_HIGH)
    nominal_gains: tuple[float, ...] = ctl.NOMINAL
    metric_names: tuple[str, ...] = ("tracking_error", "slip_fraction", "speed", "survived")
    invert_metrics: tuple[bool, ...] = (True, True, False, False)
    cost_weights: tuple[float, ...] = (0.8, 0.1, 0.1, 0.0)
    survival_metric: int | None = 3
    history_length: int = 25
    history_names: tuple[str, ...] = HISTORY_NAMES
    task_dim: int = 25
    ood_joint_side: bool = False
    braking: str = "curvature"
    bank_start: int = 0
    bank_size: int = 1024
    segment_length: int = 75
    max_steps: int = 1500
    crash_distance: float = 15.0
    crash_rule: str = "any_step"
    slip_metric: str = "skid"

    def __post_init__(self):
        if self.braking not in ctl.BRAKING_RULES:
            raise ValueError(f"braking must be one of {ctl.BRAKING_RULES}, got {self.braking!r}")
        if self.crash_rule not in CRASH_RULES:
            raise ValueError(f"crash_rule must be one of {CRASH_RULES}, got {self.crash_rule!r}")
        if self.slip_metric not in ("skid", "slip"):
            raise ValueError(f"slip_metric must be 'skid' or 'slip', got {self.slip_metric!r}")
        if self.segment_length % TASK_DS or self.task_dim != self.segment_length // TASK_DS:
            raise ValueError("task_dim must equal segment_length // 3 (segment_length a multiple of 3)")
        if self.bank_size < 1:
            raise ValueError("bank_size must be >= 1")

    # -- tasks ---------------------------------------------------------------------------
    def task_bank(self) -> trk.Track:
        """Training tracks, Track with leading axis bank_size (cached, deterministic by seed)."""
        return trk.track_bank(self.bank_start, self.bank_size)

    def tasks(self, seeds) -> trk.Track:
        """Tracks of explicit seeds (e.g. TEST_TRACK_SEEDS), leading axis len(seeds)."""
        return jax.tree.map(jnp.asarray, trk.make_tracks(seeds))

    @property
    def nominal_params(self) -> np.ndarray:
        return np.asarray(NOMINAL_PARAMS, np.float32)

    def test_tasks(self) -> trk.Track:
        """Every test car drives each of the test tracks (TEST_TRACK_SEEDS)."""
        return self.tasks(list(TEST_TRACK_SEEDS))

    def sample_task(self, key) -> trk.Track:
        bank = self.task_bank()
        return trk.take(bank, jax.random.randint(key, (), 0, self.bank_size))

    # -- episode -------------------------------------------------------------------------
    def init_state(self, params, task: trk.Track, key=None) -> SimState:
        """At rest on waypoint 0, heading along the track (gym's spawn)."""
        del key
        cp = dyn.car_params(params)
        car = dyn.rest_state(cp, task.x[0], task.y[0], task.beta0)
        return SimState(car, jnp.int32(0), jnp.zeros((6, self.history_length), jnp.float32), jnp.int32(0))

    def task_features(self, task: trk.Track, idx) -> jax.Array:
        """(task_dim,) curvature features of the next segment_length waypoints from ``idx``."""
        return trk.curvature_features(task, idx, self.segment_length, TASK_DS)

    def initial_context(self, params, task, state: SimState) -> Context:
        del params
        return Context(history=_history(state), task=self.task_features(task, state.idx))

    @staticmethod
    def _segment_start(cp, task, state: SimState):
        """Controller memory at a segment start: (target, tx, ty, lat).  The target starts 5
        waypoints past the nearest one, and lat (its lateral offset) seeds the D term."""
        px, py = dyn.hull_origin(cp, state.car)
        target = trk.locate_on(task, px, py, state.idx)[0] + 5
        tx, ty = trk.waypoint(task, target)
        return target, tx, ty, ctl.target_lateral(tx, ty, px, py, *dyn.forward(state.car.angle))

    def _step(self, cp, gains, task, sim: SimState, ctrl):
        """One control + physics step.  ctrl = (target, tx, ty, lat_prev); returns
        (sim, ctrl, log) with log a dict of () values."""
        target, tx, ty, lat_prev = ctrl
        car = sim.car
        tr = dyn.trig(car)  # cos/sin of the hull and front-wheel angles, shared by all below
        px, py = dyn.hull_origin(cp, car, tr)
        fx, fy = dyn.heading(tr)
        ids, cols = trk.view(task, sim.idx)
        idx, e, (nx, ny), curv = trk.locate(ids, cols, px, py)
        wx, wy = dyn.wheel_world(cp, car, tr)
        on_road = jnp.abs(e + (wx - px) * nx + (wy - py) * ny) < trk.HALF_WIDTH
        target, tx, ty, lat = ctl.cone_target(ids, cols, px, py, fx, fy, target, tx, ty)
        speed = dyn.speed(car)
        steer, gas, brake = ctl.act(gains, lat, lat_prev, speed, curv, self.braking)
        new_car, info = dyn.step(cp, car, steer, gas, brake, on_road, tr)
        row = jnp.stack([speed, car.ang_vel, e, steer, gas, brake])
        h = sim.hist.shape[1]
        # a select, not dynamic_update_slice: under vmap that is a scatter plus a copy of the buffer
        hist = jnp.where(jnp.arange(h) == jnp.mod(sim.steps, h), row[:, None], sim.hist)
        log = dict(speed=speed, yaw_rate=car.ang_vel, lateral_error=e, steer=steer, gas=gas, brake=brake,
                   skid=info.skid.any(), slip=info.slip.any(), on_road=on_road.all(), curv=curv,
                   target=target, idx=idx, lat=lat, x=px, y=py)
        return SimState(new_car, idx, hist, sim.steps + 1), (target, tx, ty, lat), log

    def rollout(self, params, gains, task: trk.Track, state: SimState, n_steps: int):
        """Diagnostics: ``n_steps`` steps with the controller of a segment started at ``state``,
        ignoring the segment end; returns (state, log) with log values stacked over time (n_steps,)."""
        gains = jnp.asarray(gains, jnp.float32)
        cp = dyn.car_params(params)

        def f(c, _):
            sim, ctrl, log = self._step(cp, gains, task, *c)
            return (sim, ctrl), log

        (sim, _), log = jax.lax.scan(f, (state, self._segment_start(cp, task, state)), None, length=n_steps)
        return sim, log

    def run_segment(self, params, gains, task: trk.Track, state: SimState, key=None) -> Segment:
        """Drive until the car's nearest waypoint is ``segment_length`` past the one it started
        at (<= max_steps steps).  The cone target starts 5 waypoints ahead and is carried along.

        metrics (4,) = [mean |lateral error to the centreline|, fraction of steps with any
        wheel skidding, mean speed, survived (1.0, or 0.0 after a crash)]; crashed by ``crash_rule``:
        |lateral error| >= crash_distance at some step or the segment not finished within max_steps
        ("any_step"), or not finished and its last lateral target offset >= crash_distance ("final").
        A crashed segment's metrics mix what was driven with the worst case for the uncovered
        fraction of the segment.
        """
        del key
        gains = jnp.asarray(gains, jnp.float32)
        cp = dyn.car_params(params)
        carry = jax.lax.while_loop(self.segment_running, lambda c: self.segment_step(cp, gains, task, c),
                                   self.segment_begin(cp, task, state))
        return self.segment_end(cp, task, carry)

    # The pieces of run_segment (begin, step while running, end), shared with run_points.
    def segment_begin(self, cp, task: trk.Track, state: SimState) -> SegmentCarry:
        ctrl0 = self._segment_start(cp, task, state)
        zero = jnp.zeros((), jnp.float32)
        return SegmentCarry(state, ctrl0, jnp.int32(0), (zero, zero, zero), jnp.bool_(False), ctrl0[0] - 5)

    def segment_running(self, c: SegmentCarry) -> jax.Array:
        return (c.k < self.max_steps) & ~c.hit & (c.sim.idx - c.start < self.segment_length)

    def segment_step(self, cp, gains, task: trk.Track, c: SegmentCarry) -> SegmentCarry:
        sim, ctrl, log = self._step(cp, gains, task, c.sim, c.ctrl)
        flag = log["skid"] if self.slip_metric == "skid" else log["slip"]
        new = (jnp.abs(log["lateral_error"]), flag.astype(jnp.float32), log["speed"])
        # under the "final" rule the car drives on off the road; the crash is decided at the end
        hit = c.hit | ((jnp.abs(log["lateral_error"]) >= self.crash_distance) & (self.crash_rule == "any_step"))
        return SegmentCarry(sim, ctrl, c.k + 1, tuple(a + b for a, b in zip(c.sums, new)), hit, c.start)

    def segment_end(self, cp, task: trk.Track, c: SegmentCarry) -> Segment:
        sim, start = c.sim, c.start
        finished = sim.idx - start >= self.segment_length
        px, py = dyn.hull_origin(cp, sim.car)
        sim = sim._replace(idx=trk.locate_on(task, px, py, sim.idx)[0])
        driven = jnp.stack(c.sums) / jnp.maximum(c.k, 1).astype(jnp.float32)
        # A crash or a time-out stops the car short of the segment's end.  The waypoints it did
        # not cover are charged the worst case (lateral error = crash distance, always slipping,
        # speed 0), so a crash never looks like a good short segment to the model.
        progress = jnp.clip((sim.idx - start) / self.segment_length, 0.0, 1.0).astype(jnp.float32)
        worst = jnp.asarray([self.crash_distance, 1.0, 0.0], jnp.float32)
        if self.crash_rule == "final":
            crashed = ~finished & (jnp.abs(c.ctrl[3]) >= self.crash_distance)
        else:
            crashed = c.hit | ~finished
        metrics = jnp.where(crashed, progress * driven + (1.0 - progress) * worst, driven)
        ctx = Context(history=_history(sim), task=self.task_features(task, sim.idx))
        return self.make_segment(metrics, ctx, sim, crashed)

    def run_points(self, params, gains0, gains1, tasks: trk.Track, states: SimState, keys0=None, keys1=None,
                   lanes: int | None = None, block: int = POOL_BLOCK) -> dict:
        """Dataset points: per row j, ``run_initial`` with gains0[j], then ``run_segment`` with
        gains1[j] from where it ended; the same numbers as vmapping the two, faster.

        A vmapped while loop steps every car until the slowest has finished (segments take
        ~60..1500 steps, so most lanes idle).  Here ``lanes`` cars drive at once; every
        ``block`` steps, a lane whose segment has ended starts the next one: the measured
        segment of the same point, or the first segment of the next point in the queue.
        ``lanes`` defaults to ``POOL_LANES`` of the backend.
        Leading axis J on every argument; returns dict(history (J, H, 6), task (J, T),
        crashed (J,) of the first segment, metrics (J, M) of the second).
        """
        del keys0, keys1
        n = params.shape[0]
        lanes = lanes or POOL_LANES.get(jax.default_backend(), GPU_POOL_LANES)
        n_lanes = min(lanes, n)
        take = lambda tree, i: jax.tree.map(lambda a: a[i], tree)  # noqa: E731
        begin = jax.vmap(self.segment_begin)
        end = jax.vmap(self.segment_end)
        step = jax.vmap(self.segment_step)
        running = jax.vmap(self.segment_running)
        where = lambda m, a, b: jax.tree.map(  # noqa: E731
            lambda x, y: jnp.where(m.reshape(m.shape + (1,) * (x.ndim - 1)), x, y), a, b)
        f32 = jnp.float32
        out0 = dict(history=jnp.zeros((n, self.history_length, 6), f32), task=jnp.zeros((n, self.task_dim), f32),
                    crashed=jnp.zeros((n,), bool), metrics=jnp.zeros((n, self.n_metrics), f32))

        def load(job):  # lane inputs of points ``job`` (their first segment)
            cp = jax.vmap(dyn.car_params)(params[job])
            task = take(tasks, job)
            return cp, task, jnp.asarray(gains0[job], f32), begin(cp, task, take(states, job))

        job = jnp.arange(n_lanes, dtype=jnp.int32)
        cp, task, gains, carry = load(job)
        phase = jnp.zeros((n_lanes,), jnp.int32)  # 0 first segment, 1 measured segment, 2 idle
        lane0 = (job, phase, cp, task, gains, carry, jnp.int32(n_lanes), out0)

        def outer(lane):
            job, phase, cp, task, gains, carry, queued, out = lane

            def inner(c, _):
                return where((phase < 2) & running(c), step(cp, gains, task, c), c), None

            carry = jax.lax.scan(inner, carry, None, length=block)[0]
            done = (phase < 2) & ~running(carry)
            seg = end(cp, task, carry)
            first, second = done & (phase == 0), done & (phase == 1)
            drop = lambda m: jnp.where(m, job, n)  # noqa: E731  (index n: dropped)
            out = dict(history=out["history"].at[drop(first)].set(seg.context.history, mode="drop"),
                       task=out["task"].at[drop(first)].set(seg.context.task, mode="drop"),
                       crashed=out["crashed"].at[drop(first)].set(seg.crashed, mode="drop"),
                       metrics=out["metrics"].at[drop(second)].set(seg.metrics, mode="drop"))
            # a finished first segment continues with the measured one from where it ended
            carry = where(first, begin(cp, task, seg.state), carry)
            gains = where(first, jnp.asarray(gains1[job], f32), gains)
            # a finished measured segment takes the next queued point (or idles)
            new_job = queued + jnp.cumsum(second.astype(jnp.int32)) - 1
            refill = second & (new_job < n)
            ncp, ntask, ngains, ncarry = load(jnp.where(refill, new_job, 0))
            cp, task, gains, carry = (where(refill, a, b) for a, b in
                                      ((ncp, cp), (ntask, task), (ngains, gains), (ncarry, carry)))
            job = jnp.where(refill, new_job, job)
            phase = jnp.where(first, 1, jnp.where(refill, 0, jnp.where(second, 2, phase)))
            return job, phase, cp, task, gains, carry, queued + jnp.sum(second.astype(jnp.int32)), out

        lane = jax.lax.while_loop(lambda lane: jnp.any(lane[1] < 2), outer, lane0)
        return lane[-1]


def make_system(**options) -> RaceCar:
    """The race car System; options are RaceCar's option fields (braking, bank_size, ...)."""
    fields = {f.name for f in dataclasses.fields(RaceCar)}
    unknown = set(options) - fields
    if unknown:
        raise ValueError(f"unknown racecar options {sorted(unknown)}")
    return RaceCar(**options)
