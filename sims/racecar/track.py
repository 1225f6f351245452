"""Closed race tracks generated the way gym's CarRacing builds them, stored as fixed-size arrays.

Generation runs in numpy at build time (tracks are data), vectorised over seeds; every seed
gets its own ``np.random.default_rng(seed)`` stream (gym seeds its ``np_random`` the same way),
and a rejected track is redrawn from the *same* stream, so the result is a pure function of
the seed (it reproduces gymnasium 1.3's ``CarRacing._create_track`` exactly for the seeds we
checked).  The waypoints keep their native spacing (``DETAIL_STEP`` = 3.5 units); ``Track.n``
says how many are real and every lookup wraps modulo ``n``.  Arrays have ``ROWS`` rows: the
lap, then its first ``WRAP`` rows again (so a window of up to ``WRAP`` rows starting anywhere on
the lap is one contiguous slice), then zeros.  A bank of tracks is one pytree with a leading
axis that ``jax.vmap`` can map over.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sims.constants import cached_constant

SCALE = 6.0
TRACK_RAD = 900.0 / SCALE  # 150
DETAIL_STEP = 21.0 / SCALE  # 3.5
TURN_RATE = 0.31
HALF_WIDTH = 40.0 / SCALE  # 6.67
CHECKPOINTS = 12
MAX_WALK = 2500  # gym's "no_freeze" step budget
MAX_LAPS = 4
MAX_WAYPOINTS = 400  # longer laps are rejected (seeds 0..19999 give 212..389 waypoints)
WRAP = 64  # rows of the lap repeated after its end, for contiguous windows
ROWS = MAX_WAYPOINTS + WRAP
CURV_LOOKAHEAD = 6  # waypoints ahead (~20 units, the cone height) averaged by the braking rule
START_ALPHA = 2.0 * math.pi * (-0.5) / CHECKPOINTS  # -pi/12


X, Y, TURN, CURV = range(4)  # columns of Track.table


class Track(NamedTuple):
    """One track (add a leading axis N for a bank).

    table:  (W, 4) float32, W = ROWS; rows are waypoints (rows n .. n+WRAP-1 repeat
            0 .. WRAP-1, the rest is zero padding), columns are
            X, Y   centreline waypoint coordinates,
            TURN   |heading change| at waypoint j (rad), between segments j-1->j and j->j+1,
            CURV   mean of turn[j+1 .. j+CURV_LOOKAHEAD] / TURN_RATE, clipped to [0, 1]
                   (the look-ahead curvature the braking rule reads).
    n:      ()     int32 number of real waypoints (the lap closes from n-1 to 0).
    beta0:  ()     float32 gym's track angle beta at waypoint 0 (car heading at spawn).
    seed:   ()     int32 generator seed.

    One (W, 4) table so that a step reads everything it needs near the car with a single
    contiguous slice (batched gathers are the costly op under vmap on CPU); the properties
    give the columns by name and ``xy`` (..., W, 2).
    """

    table: jax.Array
    n: jax.Array
    beta0: jax.Array
    seed: jax.Array

    @property
    def x(self):
        return self.table[..., X]

    @property
    def y(self):
        return self.table[..., Y]

    @property
    def turn(self):
        return self.table[..., TURN]

    @property
    def curv_ahead(self):
        return self.table[..., CURV]

    @property
    def xy(self):
        """(..., W, 2) waypoints."""
        return jnp.stack([self.x, self.y], axis=-1)


def _checkpoints(rng: np.random.Generator) -> np.ndarray:
    """(12, 3) rows (alpha, x, y); draws 2 uniforms per checkpoint in gym's order."""
    out = np.empty((CHECKPOINTS, 3))
    for c in range(CHECKPOINTS):
        noise = rng.uniform(0, 2 * math.pi / CHECKPOINTS)
        rad = rng.uniform(TRACK_RAD / 3, TRACK_RAD)
        alpha = 2 * math.pi * c / CHECKPOINTS + noise
        if c == 0:
            alpha, rad = 0.0, 1.5 * TRACK_RAD
        if c == CHECKPOINTS - 1:
            alpha, rad = 2 * math.pi * c / CHECKPOINTS, 1.5 * TRACK_RAD
        out[c] = (alpha, rad * math.cos(alpha), rad * math.sin(alpha))
    return out


def _walk(cps: np.ndarray):
    """Heading walk toward the checkpoints for a batch of tracks.

    cps: (B, 12, 3).  Returns alpha, beta, x, y, each (B, MAX_WALK), and length (B,) (the
    number of valid steps per track: the walk stops after MAX_LAPS+1 laps or MAX_WALK steps).
    """
    b = cps.shape[0]
    rows = np.arange(b)
    x = np.full(b, 1.5 * TRACK_RAD)
    y = np.zeros(b)
    beta = np.zeros(b)
    dest_i = np.zeros(b, np.int64)
    laps = np.zeros(b, np.int64)
    other_side = np.zeros(b, bool)
    alive = np.ones(b, bool)
    length = np.zeros(b, np.int64)
    rec = np.zeros((4, b, MAX_WALK))
    k_range = np.arange(CHECKPOINTS)
    for step in range(MAX_WALK):
        alpha = np.arctan2(y, x)
        crossed = other_side & (alpha > 0)
        laps = laps + crossed
        other_side = np.where(crossed, False, other_side)
        neg = alpha < 0
        other_side = other_side | neg
        alpha = np.where(neg, alpha + 2 * math.pi, alpha)
        # next checkpoint (index >= dest_i within this cycle) that lies ahead in angle; if none,
        # start the next cycle at checkpoint 0 with alpha shifted down by 2 pi
        k0 = dest_i % CHECKPOINTS
        ok = (k_range[None, :] >= k0[:, None]) & (alpha[:, None] <= cps[:, :, 0])
        found = ok.any(axis=1)
        k = np.where(found, np.argmax(ok, axis=1), 0)
        dest_i = np.where(found, dest_i - k0 + k, dest_i - k0 + CHECKPOINTS)
        alpha = np.where(found, alpha, alpha - 2 * math.pi)
        dest_x, dest_y = cps[rows, k, 1], cps[rows, k, 2]
        r1x, r1y = np.cos(beta), np.sin(beta)
        p1x, p1y = -r1y, r1x
        proj = (r1x * (dest_x - x) + r1y * (dest_y - y)) * SCALE
        beta = beta - 2 * math.pi * np.ceil((beta - alpha - 1.5 * math.pi) / (2 * math.pi)).clip(0)
        beta = beta + 2 * math.pi * np.ceil((alpha - beta - 1.5 * math.pi) / (2 * math.pi)).clip(0)
        prev_beta = beta
        turn = np.minimum(TURN_RATE, np.abs(0.001 * proj))
        beta = np.where(proj > 0.3, beta - turn, np.where(proj < -0.3, beta + turn, beta))
        x = x + p1x * DETAIL_STEP
        y = y + p1y * DETAIL_STEP
        rec[:, :, step] = (alpha, 0.5 * (prev_beta + beta), x, y)
        length = length + alive
        alive = alive & (laps <= MAX_LAPS)
        if not alive.any():
            break
    return rec[0], rec[1], rec[2], rec[3], length


def _close_lap(alpha: np.ndarray, length: int):
    """(start, stop) of the last full lap between two crossings of START_ALPHA, or None."""
    a = alpha[:length]
    cross = np.nonzero((a[1:] > START_ALPHA) & (a[:-1] <= START_ALPHA))[0] + 1
    if len(cross) < 2:
        return None
    i2, i1 = cross[-1], cross[-2]
    return int(i1), int(i2) - 1


def _generate_raw(seeds: Sequence[int]) -> list[np.ndarray]:
    """(n_i, 4) arrays (alpha, beta, x, y) per seed, retrying rejected tracks on the same stream."""
    rngs = {s: np.random.default_rng(int(s)) for s in seeds}
    result: dict[int, np.ndarray] = {}
    pending = list(dict.fromkeys(int(s) for s in seeds))
    for _attempt in range(100):
        if not pending:
            break
        cps = np.stack([_checkpoints(rngs[s]) for s in pending])
        al, be, xs, ys, lens = _walk(cps)
        retry = []
        for j, s in enumerate(pending):
            lap = _close_lap(al[j], int(lens[j]))
            if lap is None:
                retry.append(s)
                continue
            a, b = lap
            t = np.stack([al[j, a:b], be[j, a:b], xs[j, a:b], ys[j, a:b]], axis=1)
            fb = t[0, 1]
            gap = math.sqrt((math.cos(fb) * (t[0, 2] - t[-1, 2])) ** 2 + (math.sin(fb) * (t[0, 3] - t[-1, 3])) ** 2)
            if gap > DETAIL_STEP or not (8 <= len(t) <= MAX_WAYPOINTS):
                retry.append(s)
                continue
            result[s] = t
        pending = retry
    if pending:
        raise RuntimeError(f"could not build a track for seeds {pending[:5]}")
    return [result[int(s)] for s in seeds]


def _turns(xy: np.ndarray) -> np.ndarray:
    """(n,) |heading change| at each waypoint of a closed polyline xy (n, 2)."""
    d = np.roll(xy, -1, axis=0) - xy
    h = np.arctan2(d[:, 1], d[:, 0])
    dh = h - np.roll(h, 1)
    return np.abs((dh + math.pi) % (2 * math.pi) - math.pi)


def _pack(seed: int, raw: np.ndarray) -> dict:
    n = len(raw)
    xy = raw[:, 2:4]
    turn = _turns(xy)
    ahead = np.stack([np.roll(turn, -k) for k in range(1, CURV_LOOKAHEAD + 1)]).mean(axis=0)
    curv = np.clip(ahead / TURN_RATE, 0.0, 1.0)

    def ext(a):
        a = np.concatenate([a, a[:WRAP]], axis=0)
        return np.pad(a, [(0, ROWS - len(a))] + [(0, 0)] * (a.ndim - 1)).astype(np.float32)

    return dict(
        table=np.stack([ext(xy[:, 0]), ext(xy[:, 1]), ext(turn), ext(curv)], axis=1),
        n=np.int32(n),
        beta0=np.float32(raw[0, 1]),
        seed=np.int32(seed),
    )


def make_tracks(seeds: Sequence[int]) -> Track:
    """Stack the tracks of ``seeds`` into one Track with leading axis N = len(seeds) (numpy leaves)."""
    seeds = [int(s) for s in seeds]
    packed = [_pack(s, r) for s, r in zip(seeds, _generate_raw(seeds))]
    return Track(**{f: np.stack([p[f] for p in packed]) for f in Track._fields})


def make_track(seed: int) -> Track:
    """A single Track (no leading axis) as jax arrays."""
    return jax.tree.map(lambda a: jnp.asarray(a[0]), make_tracks([seed]))


@cached_constant
def track_bank(start: int, count: int) -> Track:
    """Cached bank of the tracks with seeds start .. start+count-1, as jax arrays (N, ...),
    concrete even when first asked for inside a trace (``cached_constant``)."""
    return jax.tree.map(jnp.asarray, make_tracks(range(start, start + count)))


def take(bank: Track, i) -> Track:
    """Track ``i`` of a bank (works on traced ``i``)."""
    return jax.tree.map(lambda a: a[i], bank)


# -- queries on one track (jit/vmap friendly) -------------------------------------------------
def window(track: Track, start, size: int) -> jax.Array:
    """(size, 4) table rows start .. start+size-1 (modulo n): one contiguous slice."""
    if size > WRAP:
        raise ValueError(f"window size {size} > WRAP {WRAP}")
    return jax.lax.dynamic_slice(track.table, (jnp.mod(start, track.n), 0), (size, 4))


def first_argmin(v):
    """Index of the first minimum of a 1-D array (two plain reductions; cheaper than argmin,
    a variadic reduction, under vmap on CPU)."""
    iota = jnp.arange(v.shape[0], dtype=jnp.int32)
    return jnp.min(jnp.where(v == jnp.min(v), iota, v.shape[0]))


def pick(v, sel):
    """v[k] where the 1-D mask ``sel`` is True at k only (0 if nowhere)."""
    return jnp.sum(jnp.where(sel, v, 0.0))


LOCATE_BACK = 3  # waypoints behind the tracked index searched each step
LOCATE_AHEAD = 24  # ... and ahead (84 units: follows a car that cuts across a hairpin to the far leg)
VIEW = LOCATE_BACK + LOCATE_AHEAD + 3  # columns idx-BACK-1 .. idx+AHEAD+1 of the local view


def view(track: Track, idx) -> tuple[jax.Array, jax.Array]:
    """The local view the step reads: (ids (VIEW,) unbounded waypoint indices, cols (4, VIEW)
    the table columns X, Y, TURN, CURV of those waypoints)."""
    start = idx - LOCATE_BACK - 1
    return start + jnp.arange(VIEW, dtype=jnp.int32), window(track, start, VIEW).T


def _segment(ax, ay, bx, by, px, py):
    """Distance of p to segment a-b: (|d|, signed d (left of a->b > 0), unit left normal nx, ny)."""
    abx, aby = bx - ax, by - ay
    l2 = jnp.maximum(abx * abx + aby * aby, 1e-9)
    rx, ry = px - ax, py - ay
    u = jnp.clip((rx * abx + ry * aby) / l2, 0.0, 1.0)
    qx, qy = rx - u * abx, ry - u * aby
    d = jnp.sqrt(qx * qx + qy * qy)
    inv = jax.lax.rsqrt(l2)
    return d, jnp.where(abx * ry - aby * rx >= 0, d, -d), -aby * inv, abx * inv


def locate(ids, cols, px, py):
    """Nearest waypoint and lateral error from the local view of ``view(track, idx)``.

    Searches waypoints idx-LOCATE_BACK .. idx+LOCATE_AHEAD for the one nearest to (px, py).
    Returns (new_idx () unbounded int, lateral () signed distance to the centreline polyline
    through its two adjacent segments, left > 0, (nx, ny) unit left normal of the nearer
    segment, curv () the CURV row at new_idx).
    """
    m = VIEW - 2
    wx, wy = cols[X], cols[Y]
    j = first_argmin((wx[1 : m + 1] - px) ** 2 + (wy[1 : m + 1] - py) ** 2)
    # waypoints j, j+1, j+2 of the view (the nearest is j+1): one small slice (a gather under
    # vmap) instead of masked sums over the whole view
    near = jax.lax.dynamic_slice(cols, (0, j), (4, 3))
    (ax, bx, cx), (ay, by, cy) = near[X], near[Y]
    d1, s1, n1x, n1y = _segment(ax, ay, bx, by, px, py)
    d2, s2, n2x, n2y = _segment(bx, by, cx, cy, px, py)
    first = d1 <= d2
    return (ids[1] + j, jnp.where(first, s1, s2), (jnp.where(first, n1x, n2x), jnp.where(first, n1y, n2y)),
            near[CURV, 1])


def locate_on(track: Track, px, py, idx):
    """``locate`` from the previous index ``idx`` (builds the view); same returns."""
    return locate(*view(track, idx), px, py)


def waypoint(track: Track, i):
    """(x, y) of the waypoint(s) at unbounded integer index ``i`` (wraps modulo n)."""
    j = jnp.mod(i, track.n)
    return track.table[j, X], track.table[j, Y]


def curvature_features(track: Track, idx, length: int = 75, ds: int = 3) -> jax.Array:
    """(length // ds,) turn angle (rad) at waypoints idx + 0, ds, 2 ds, ... of the next ``length``.

    Same layout as the original encoding: the value at the first and the last of the ``length``
    waypoints is 0 (no heading on both sides inside the window), then ``[::ds]``.
    """
    offs = jnp.arange(0, length, ds)
    k = track.table[jnp.mod(idx + offs, track.n), TURN]
    return jnp.where((offs == 0) | (offs == length - 1), 0.0, k)
