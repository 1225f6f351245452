"""Batch sweeps over physical-parameter ranges: ``python -m experiments.sweep --system S --param ...``.

Take a trained model and ask how the adapted gains and the reward change as one or more physical
parameters move over a range, every other parameter held at the system's nominal value (or
``--base`` values)::

    python -m experiments.sweep --system racecar --param friction_limit=200:500:32
    python -m experiments.sweep --system quadrotor --system-option backend=analytic \\
        --param mass=0.02:0.09:8 --param Ixx+Iyy+Izz=2e-6:9e-4:8:log

``--param NAME=LO:HI:N`` is N linearly spaced values, ``NAME=LO:HI:N:log`` N log-spaced ones,
``NAME=V1,V2,...`` explicit values; ``A+B=...`` sets the parameters A and B to the same value.
Several ``--param`` flags make a grid (the first flag varies slowest).  Every (grid point x task x
seed) of one method is one vmapped, device-sharded evaluation (:func:`occam_jax.evaluate.evaluate`),
split into equal-sized chunks only for progress and resumable writes; every chunk re-uses one
compiled program.

Output under ``<results>/<system>/sweeps/<name>/``:

* ``runs.csv``: one row per run: swept values, task index, seed, method, final reward (mean reported
  reward of the last ``last_k`` trials, 0 once crashed), crashed, launched, the gains and raw metrics
  of the last trial the run drove (the crash trial for a crashed run);
* ``summary.md`` / ``summary.csv``: per grid point, mean ± std final reward and crash % per method
  over launched runs, and the adaptive methods' mean final gains over runs without a crash;
* ``gains_vs_<param>.png``, ``reward_vs_<param>.png`` and, for grids, ``occam_minus_nominal.png``;
* ``sweep.json`` (the settings) and ``chunks/<method>/`` (finished chunks; a rerun computes only
  what is missing).  A folder holding a sweep with other settings is never resumed silently.

The reward is the system's fixed reporting normaliser (:meth:`occam_jax.system.System.reward`).
Under ``python -m experiments.launch -n N -- -m experiments.sweep ...`` every process evaluates its
shard of each chunk and process 0 writes the files.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import itertools
import json
import math
import re
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from experiments import report
from occam_jax.evaluate import Episode, evaluate

DEFAULT_METHODS = ("OCCAM", "Nominal")
DEFAULT_MAX_GB = 4.0


class SweepError(ValueError):
    """Bad sweep input; the message is one line."""


# ---------------------------------------------------------------------------------------
# parameter ranges and the grid
@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept direction: the parameters ``indices`` all take each of ``values`` in turn."""

    label: str  # as written, e.g. "friction_limit" or "Ixx+Iyy+Izz"
    indices: tuple[int, ...]
    values: tuple[float, ...]
    log: bool = False

    @property
    def n(self) -> int:
        return len(self.values)


def _float(text: str, spec: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise SweepError(f"--param {spec!r}: {text!r} is not a number") from None
    if not math.isfinite(x):
        raise SweepError(f"--param {spec!r}: {text!r} is not finite")
    return x


def _names(label: str, names: tuple[str, ...], spec: str, flag: str = "--param") -> tuple[int, ...]:
    parts = [p.strip() for p in label.split("+")]
    for p in parts:
        if p not in names:
            raise SweepError(f"{flag} {spec!r}: unknown parameter {p!r}; valid parameters: {', '.join(names)}")
    if len(set(parts)) != len(parts):
        raise SweepError(f"{flag} {spec!r}: a parameter is named twice")
    return tuple(names.index(p) for p in parts)


def parse_axis(spec: str, names: tuple[str, ...]) -> Axis:
    """``NAME=LO:HI:N[:log|:lin]``, ``NAME=V1,V2,...`` or ``A+B=...`` -> :class:`Axis`."""
    usage = "expected NAME=LO:HI:N[:log] or NAME=V1,V2,..."
    if spec.count("=") != 1:
        raise SweepError(f"--param {spec!r}: {usage}")
    label, rng = (s.strip() for s in spec.split("="))
    if not label or not rng:
        raise SweepError(f"--param {spec!r}: {usage}")
    indices = _names(label, names, spec)
    if ":" in rng:
        parts = rng.split(":")
        if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] not in ("log", "lin")):
            raise SweepError(f"--param {spec!r}: {usage}")
        lo, hi = _float(parts[0], spec), _float(parts[1], spec)
        if not re.fullmatch(r"\d+", parts[2].strip()) or int(parts[2]) < 1:
            raise SweepError(f"--param {spec!r}: the count {parts[2]!r} must be a whole number >= 1")
        n, log = int(parts[2]), len(parts) == 4 and parts[3] == "log"
        if lo > hi:
            raise SweepError(f"--param {spec!r}: LO {lo:g} > HI {hi:g}")
        if n == 1 and lo != hi:
            raise SweepError(f"--param {spec!r}: one value needs LO == HI (or write NAME=VALUE)")
        if log and lo <= 0:
            raise SweepError(f"--param {spec!r}: a log range needs LO > 0, got {lo:g}")
        values = np.geomspace(lo, hi, n) if log else np.linspace(lo, hi, n)
        values[0], values[-1] = lo, hi  # exact end points
    else:
        values = [_float(v.strip(), spec) for v in rng.split(",")]
        log = False
    return Axis(label, indices, tuple(float(v) for v in values), log)


def parse_base(spec: str | None, system) -> np.ndarray:
    """(P,) the fixed parameters: the system's ``nominal_params`` (training-box centre if it has
    none), with ``NAME=VALUE,NAME=VALUE`` from ``spec`` replacing single entries."""
    space = system.params
    nominal = getattr(system, "nominal_params", None)
    if nominal is None:
        nominal = 0.5 * (np.asarray(space.train.low) + np.asarray(space.train.high))
    base = np.asarray(nominal, np.float64).copy()
    for item in (spec or "").split(","):
        if not item.strip():
            continue
        if item.count("=") != 1:
            raise SweepError(f"--base {spec!r}: expected NAME=VALUE[,NAME=VALUE...]")
        name, value = (s.strip() for s in item.split("="))
        if "+" in name:
            raise SweepError(f"--base {spec!r}: one parameter per NAME=VALUE")
        (i,) = _names(name, space.names, spec, "--base")
        base[i] = _float(value, spec)
    return base


def check_box(axes: list[Axis], base: np.ndarray, space, allow_outside: bool = False) -> list[str]:
    """Raise :class:`SweepError` for swept or base values outside the full box (or, with
    ``allow_outside``, return one warning line per such parameter)."""
    lo, hi = np.asarray(space.full.low), np.asarray(space.full.high)
    tol = 1e-6 * np.maximum(hi - lo, 1e-30)
    swept = {i for a in axes for i in a.indices}
    checks = [(a.label, i, min(a.values), max(a.values)) for a in axes for i in a.indices]
    checks += [("--base", i, base[i], base[i]) for i in range(len(base)) if i not in swept]
    warnings = []
    for label, i, vmin, vmax in checks:
        if vmin < lo[i] - tol[i] or vmax > hi[i] + tol[i]:
            what = f"{vmin:g}..{vmax:g}" if vmin != vmax else f"{vmin:g}"
            msg = (f"{label}: {space.names[i]} = {what} lies outside the system's full box "
                   f"[{lo[i]:g}, {hi[i]:g}]")
            if not allow_outside:
                raise SweepError(f"{msg}; pass --allow-outside to run it anyway")
            warnings.append(f"warning: {msg} (--allow-outside: the model extrapolates)")
    return warnings


def grid(axes: list[Axis], base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every combination of the axes' values (first axis slowest): points (N, P) float32 with the
    other parameters at ``base``, and the swept values (N, n_axes) float64."""
    if not axes:
        raise SweepError("give at least one --param NAME=LO:HI:N")
    seen = [i for a in axes for i in a.indices]
    if len(set(seen)) != len(seen):
        raise SweepError("a parameter appears in two --param flags")
    values = np.asarray(list(itertools.product(*(a.values for a in axes))), np.float64)
    points = np.repeat(np.asarray(base, np.float64)[None], len(values), axis=0)
    for k, a in enumerate(axes):
        for i in a.indices:
            points[:, i] = values[:, k]
    return points.astype(np.float32), values


# ---------------------------------------------------------------------------------------
# tasks, seeds and memory
def parse_indices(spec: str, what: str, n_max: int | None = None) -> list[int]:
    """``"0,2,5"``, ``"0:3"`` (= 0,1,2) or ``"all"`` (needs ``n_max``) -> indices."""
    spec = spec.strip()
    try:
        if spec == "all":
            if n_max is None:
                raise SweepError(f"--{what} all: this system has no fixed {what}; give indices, e.g. 0:4")
            out = list(range(n_max))
        elif ":" in spec:
            a, b = spec.split(":")
            out = list(range(int(a or 0), int(b) if b else (n_max if n_max is not None else -1)))
        else:
            out = [int(v) for v in spec.split(",")]
    except ValueError:
        raise SweepError(f"--{what} {spec!r}: expected 'all', 'A:B' or a comma-separated list of integers") from None
    if not out:
        raise SweepError(f"--{what} {spec!r}: selects nothing")
    if len(set(out)) != len(out):
        raise SweepError(f"--{what} {spec!r}: an index appears twice")
    if any(i < 0 for i in out) or (n_max is not None and max(out) >= n_max):
        bound = f" (the system has {n_max}: 0..{n_max - 1})" if n_max is not None else ""
        raise SweepError(f"--{what} {spec!r}: index out of range{bound}")
    return out


def task_set(system, spec: str | None, seed: int = 1234) -> tuple[Any, list[int]]:
    """The tasks (leading axis K) and their indices: the system's fixed test tasks (all by default),
    or, for systems without them, task i = ``sample_task(fold_in(PRNGKey(seed), i))`` (default [0])."""
    fixed = system.test_tasks()
    if fixed is None:
        ids = parse_indices(spec or "0", "tasks")
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(np.asarray(ids))
        return jax.tree.map(np.asarray, jax.vmap(system.sample_task)(keys)), ids
    n = jax.tree.leaves(fixed)[0].shape[0]
    ids = parse_indices(spec or "all", "tasks", n)
    return jax.tree.map(lambda x: np.asarray(x)[np.asarray(ids)], fixed), ids


def estimate_bytes(system, n_runs: int, n_trials: int, chunk_runs: int, task_bytes: int, n_methods: int,
                   n_bases: int = 0, n_samples: int = 0, hidden: int = 0) -> int:
    """Rough host + device memory of a sweep: every method's episodes (kept for the reports) plus one
    chunk's inputs and working set (the search scores ``n_samples`` candidates per run)."""
    G, M, P = system.n_gains, system.n_metrics, system.params.dim
    per_run_out = 4 * n_trials * (G + M + n_bases + 6) + 8
    held = n_methods * n_runs * per_run_out
    working = chunk_runs * (task_bytes + 4 * P + 8 + 2 * per_run_out + 16 * n_samples * (G + n_bases * M + hidden))
    return int(held + working)


# ---------------------------------------------------------------------------------------
# the evaluation
class MethodSpec(NamedTuple):
    """An adapter, the system it runs on, and a fingerprint of what defines it (None: never resume)."""

    adapter: Any
    system: Any
    fingerprint: str | None = None
    adaptive: bool = True  # False for fixed-gain baselines (their gains are not plotted)


def _hash(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p.tobytes() if isinstance(p, np.ndarray) else repr(p).encode())
        h.update(b"|")
    return h.hexdigest()[:16]


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", text).strip("_").lower()


def _save(path: Path, ep: Episode, fp: str) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, fingerprint=np.asarray(fp), **ep._asdict())
    tmp.replace(path)


def _load(path: Path, fp: str) -> Episode | None:
    if not path.exists():
        return None
    try:
        with np.load(path) as f:
            if str(f["fingerprint"]) != fp:
                return None
            return Episode(**{k: f[k] for k in Episode._fields})
    except (OSError, ValueError, KeyError):  # corrupt or partial: recompute
        return None


def evaluate_points(method: MethodSpec, points, tasks, seeds, n_trials: int, chunk_rows: int | None = None,
                    schedules=None, folder: Path | None = None, base_fp: str = "", progress: bool = True,
                    desc: str = "sweep", reuse: bool = True) -> tuple[Episode, int]:
    """Every (point x task) row with every seed: an Episode shaped (N*K, S, ...), rows point-major.

    points (N, P); tasks leading axis K; schedules (N, T, P) optional.  Rows are split into chunks of
    ``chunk_rows`` (the last one padded to the same size, so one program serves them all); with
    ``folder`` and a method fingerprint, finished chunks are saved there (by process 0 of a
    multi-process run) and, with ``reuse``, re-used.  Returns the Episode and the number of chunks
    computed (not re-used).
    """
    from tqdm.auto import tqdm

    points = np.asarray(points, np.float32)
    K = jax.tree.leaves(tasks)[0].shape[0]
    n_rows, S = points.shape[0] * K, len(seeds)
    rows = min(chunk_rows or n_rows, n_rows)
    resume = folder is not None and method.fingerprint is not None
    writer = resume and jax.process_index() == 0
    if writer:
        folder.mkdir(parents=True, exist_ok=True)
    parts, computed = [], 0
    with tqdm(total=n_rows * S, desc=desc, unit="run", disable=not progress) as bar:
        for c, start in enumerate(range(0, n_rows, rows)):
            m = min(rows, n_rows - start)
            path = folder / f"chunk_{c:05d}.npz" if resume else None
            fp = _hash(base_fp, method.fingerprint, c, rows)
            ep = _load(path, fp) if resume and reuse else None
            if ep is None:
                idx = start + np.minimum(np.arange(rows), m - 1)  # pad by repeating the last row
                sched = None if schedules is None else np.asarray(schedules, np.float32)[idx // K]
                ep = evaluate(method.system, method.adapter, points[idx // K],
                              jax.tree.map(lambda x: np.asarray(x)[idx % K], tasks), list(seeds), n_trials,
                              chunk=rows * S, progress=False, param_schedules=sched)
                ep = Episode(*(np.asarray(x)[:m] for x in ep))
                computed += 1
                if writer:
                    _save(path, ep, fp)
            parts.append(ep)
            bar.update(m * S)
    return Episode(*(np.concatenate(xs) for xs in zip(*parts))), computed


def last_trial(ep: Episode) -> np.ndarray:
    """(R, S) index of the last trial each run drove (its crash trial if it crashed; -1 if never launched)."""
    return ep.alive.sum(-1) - 1


def run_summary(ep: Episode, last_k: int) -> dict:
    """Per-run numbers of an Episode (R, S, T, ...): final reward, crashed, launched, final gains (R, S, G)
    and final metrics (R, S, M) of the last trial driven (NaN when never launched)."""
    reward = np.where(ep.alive & ~ep.crashed, ep.reward, 0.0)[..., -last_k:].mean(-1)
    t = last_trial(ep)
    take = lambda x: np.take_along_axis(x, np.maximum(t, 0)[..., None, None], axis=2)[:, :, 0]  # noqa: E731
    never = (t < 0)[..., None]
    return dict(reward=np.where(ep.launched, reward, np.nan), crashed=ep.crashed.any(-1), launched=ep.launched,
                gains=np.where(never, np.nan, take(ep.gains)), metrics=np.where(never, np.nan, take(ep.metrics)))


@dataclasses.dataclass
class SweepResult:
    system: Any
    axes: list
    base: np.ndarray
    points: np.ndarray  # (N, P)
    values: np.ndarray  # (N, n_axes)
    task_ids: list
    seeds: list
    episodes: dict  # method -> Episode (N*K, S, ...)
    runs: dict  # method -> run_summary(...) reshaped (N, K, S, ...)
    adaptive: dict  # method -> bool
    seconds: dict  # method -> wall time
    computed: dict  # method -> chunks computed
    last_k: int = 5  # final reward = mean of the last last_k trials


def run_sweep(system, axes: list[Axis], base, tasks, task_ids: list[int], seeds, n_trials: int,
              methods: dict[str, MethodSpec], last_k: int = 5, chunk_runs: int = 256, out: Path | None = None,
              base_fp: str = "", progress: bool = True, reuse: bool = True) -> SweepResult:
    """Evaluate every method on every (grid point x task x seed); with ``out``, chunks are resumable
    under ``out/chunks/<method>/`` (methods with a fingerprint only)."""
    points, values = grid(axes, base)
    N, K, S = len(points), len(task_ids), len(seeds)
    rows = max(1, chunk_runs // S)
    eps, runs, secs, computed = {}, {}, {}, {}
    for name, m in methods.items():
        t0 = time.time()
        folder = None if out is None else out / "chunks" / slug(name)
        ep, computed[name] = evaluate_points(m, points, tasks, seeds, n_trials, rows, folder=folder,
                                             base_fp=base_fp, progress=progress, desc=f"sweep: {name}", reuse=reuse)
        secs[name] = time.time() - t0
        eps[name] = ep
        runs[name] = {k: v.reshape((N, K, S) + v.shape[2:]) for k, v in run_summary(ep, last_k).items()}
    return SweepResult(system, list(axes), np.asarray(base), points, values, list(task_ids), list(seeds), eps, runs,
                       {k: m.adaptive for k, m in methods.items()}, secs, computed, last_k)


# ---------------------------------------------------------------------------------------
# reports
def write_runs_csv(res: SweepResult, path: Path) -> int:
    """One row per run (streamed); returns the number of rows."""
    s = res.system
    head = ([a.label for a in res.axes] + ["point", "task", "seed", "method", "final_reward", "crashed", "launched"]
            + [f"gain:{g}" for g in s.gain_names] + [f"metric:{m}" for m in s.metric_names])
    n = 0
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for name, r in res.runs.items():
            N, K, S = r["reward"].shape
            for i, k, j in itertools.product(range(N), range(K), range(S)):
                w.writerow([f"{v:.6g}" for v in res.values[i]] + [i, res.task_ids[k], res.seeds[j], name,
                           f"{r['reward'][i, k, j]:.6g}", int(r["crashed"][i, k, j]), int(r["launched"][i, k, j])]
                           + [f"{x:.6g}" for x in r["gains"][i, k, j]] + [f"{x:.6g}" for x in r["metrics"][i, k, j]])
                n += 1
    return n


def point_stats(r: dict):
    """Per point (N,): mean/std reward and crash fraction over launched runs; mean final gains (N, G)
    over launched runs without a crash."""
    N = r["reward"].shape[0]
    launched = r["launched"].reshape(N, -1)
    reward = r["reward"].reshape(N, -1)
    crashed = r["crashed"].reshape(N, -1)
    ok = launched & ~crashed
    gains = r["gains"].reshape(N, launched.shape[1], -1)
    with np.errstate(all="ignore"):
        mean = np.array([reward[i][launched[i]].mean() if launched[i].any() else np.nan for i in range(N)])
        std = np.array([reward[i][launched[i]].std() if launched[i].any() else np.nan for i in range(N)])
        crash = np.array([crashed[i][launched[i]].mean() if launched[i].any() else np.nan for i in range(N)])
        g = np.stack([gains[i][ok[i]].mean(0) if ok[i].any() else np.full(gains.shape[-1], np.nan)
                      for i in range(N)])
    return mean, std, crash, g


def _fmt(x: float, spec: str = ".3g") -> str:
    return format(x, spec) if np.isfinite(x) else "-"


def summary_rows(res: SweepResult) -> list[dict]:
    """One row per grid point ("-": no launched run, or no run without a crash for the gains)."""
    stats = {name: point_stats(r) for name, r in res.runs.items()}
    first = next(iter(res.runs.values()))
    rows = []
    for i in range(len(res.points)):
        row = {a.label: f"{v:.4g}" for a, v in zip(res.axes, res.values[i])}
        row["launched runs"] = int(first["launched"][i].sum())
        for name, (mean, std, crash, _) in stats.items():
            row[f"{name} reward"] = f"{mean[i]:.3f} ± {std[i]:.3f}" if np.isfinite(mean[i]) else "-"
            if res.system.is_robot:
                row[f"{name} crash %"] = _fmt(100 * crash[i], ".0f")
        for name, (_, _, _, g) in stats.items():
            if res.adaptive[name]:
                row.update({f"{name} {gn}": _fmt(g[i, j]) for j, gn in enumerate(res.system.gain_names)})
        rows.append(row)
    return rows


def header_lines(res: SweepResult, options: dict | None = None, model: str | None = None) -> list[str]:
    s = res.system
    K, S = len(res.task_ids), len(res.seeds)
    swept = {i for a in res.axes for i in a.indices}
    fixed = ", ".join(f"{n}={res.base[i]:.4g}" for i, n in enumerate(s.params.names) if i not in swept)
    lines = [f"## {s.name} sweep: " + " x ".join(f"{a.label} ({a.n} {'log-' if a.log else ''}values)"
                                                 for a in res.axes), "",
             f"- {len(res.points)} points x {K} tasks x {S} seeds = {len(res.points) * K * S} runs per method; "
             f"methods: {', '.join(res.runs)}",
             f"- fixed parameters: {fixed or '(none)'}",
             f"- tasks: {res.task_ids}; seeds: {res.seeds}; {res.episodes[next(iter(res.episodes))].reward.shape[-1]} "
             f"trials; reward: the fixed reporting normaliser, final = mean of the last {res.last_k} trials"
             + (" (0 once crashed)" if s.is_robot else "")]
    if options:
        lines.append(f"- system options: {', '.join(f'{k}={v}' for k, v in options.items())}"
                     + (" (analytic rigid-body backend, not MuJoCo MJX)" if options.get("backend") == "analytic"
                        else ""))
    if model:
        lines.append(f"- model: {model}")
    return lines + [""]


def _shade_train(ax, axis: Axis, space) -> None:
    lo = max(space.train.low[i] for i in axis.indices)
    hi = min(space.train.high[i] for i in axis.indices)
    if lo < hi:
        ax.axvspan(lo, hi, alpha=0.1, color="g")


def _marginal(values: np.ndarray, k: int, per_run: np.ndarray, mask: np.ndarray, axis: Axis):
    """Mean and std of ``per_run`` (N, ...runs, [G]) over runs with ``mask`` and every point with axis k
    at each of its values -> (n_k, [G]) each."""
    means, stds = [], []
    for v in axis.values:
        sel = values[:, k] == v
        x = per_run[sel].reshape((-1,) + per_run.shape[mask.ndim:])
        keep = mask[sel].reshape(-1)
        with np.errstate(all="ignore"):
            means.append(x[keep].mean(0) if keep.any() else np.full(x.shape[1:], np.nan))
            stds.append(x[keep].std(0) if keep.any() else np.full(x.shape[1:], np.nan))
    return np.asarray(means), np.asarray(stds)


def plot_gains(res: SweepResult, k: int, path: Path, title: str | None = None) -> None:
    """Final gains of the adaptive methods (runs without a crash) against axis ``k`` (mean over every
    other axis, task and seed; ± std band), the nominal gains dashed, the training range shaded."""
    plt = report._plt()
    s, axis = res.system, res.axes[k]
    cols = min(3, s.n_gains)
    nrows = -(-s.n_gains // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.7 * cols, 3.0 * nrows), squeeze=False)
    for name, r in res.runs.items():
        if not res.adaptive[name]:
            continue
        mean, std = _marginal(res.values, k, r["gains"], r["launched"] & ~r["crashed"], axis)
        for j, ax in enumerate(axes.reshape(-1)[: s.n_gains]):
            ax.plot(axis.values, mean[:, j], marker="o", ms=3, label=name)
            ax.fill_between(axis.values, mean[:, j] - std[:, j], mean[:, j] + std[:, j], alpha=0.15)
    for j, ax in enumerate(axes.reshape(-1)):
        if j >= s.n_gains:
            ax.set_visible(False)
            continue
        ax.axhline(s.nominal_gains[j], color="k", ls="--", lw=0.8)
        _shade_train(ax, axis, s.params)
        ax.set_title(s.gain_names[j])
        ax.set_xlabel(axis.label)
        if axis.log:
            ax.set_xscale("log")
    axes.reshape(-1)[0].legend(fontsize=7)
    fig.suptitle(title or f"{s.name}: final adapted gains vs {axis.label} (dashed: nominal, shaded: training range)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_reward(res: SweepResult, k: int, path: Path) -> None:
    """Final reward (± std) and crash % per method against axis ``k``."""
    plt = report._plt()
    s, axis = res.system, res.axes[k]
    fig, panels = plt.subplots(1, 1 + s.is_robot, figsize=(5 + 5 * s.is_robot, 3.8), squeeze=False)
    a1 = panels[0, 0]
    for name, r in res.runs.items():
        mean, std = _marginal(res.values, k, r["reward"], r["launched"], axis)
        a1.plot(axis.values, mean, marker="o", ms=3, label=name)
        a1.fill_between(axis.values, mean - std, mean + std, alpha=0.15)
        if s.is_robot:
            crash, _ = _marginal(res.values, k, r["crashed"].astype(float), r["launched"], axis)
            panels[0, 1].plot(axis.values, 100 * crash, marker="o", ms=3, label=name)
    for ax, lab in zip(panels[0], ("final reward", "crash %")):
        _shade_train(ax, axis, s.params)
        ax.set_xlabel(axis.label)
        ax.set_ylabel(lab)
        if axis.log:
            ax.set_xscale("log")
    a1.legend(fontsize=8)
    what = "final reward and crashes" if s.is_robot else "final reward"
    fig.suptitle(f"{s.name}: {what} vs {axis.label} (shaded: training range)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def difference_grid(res: SweepResult, a: str = "OCCAM", b: str = "Nominal") -> np.ndarray:
    """(n_0, n_1) mean over tasks, seeds (and further axes) of reward(a) - reward(b), paired runs
    launched in both; the first two axes index the grid."""
    d = res.runs[a]["reward"] - res.runs[b]["reward"]  # NaN where not launched
    n0, n1 = res.axes[0].n, res.axes[1].n
    d = d.reshape(n0, n1, -1)
    with warnings.catch_warnings():  # cells without a run launched in both: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(d, axis=-1)


def plot_difference(res: SweepResult, path: Path, a: str = "OCCAM", b: str = "Nominal") -> None:
    plt = report._plt()
    d = difference_grid(res, a, b)
    a0, a1 = res.axes[0], res.axes[1]
    lim = np.nanmax(np.abs(d)) if np.isfinite(d).any() else 1.0
    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * a1.n + 1.5, 1.0 + 0.5 * a0.n))
    im = ax.imshow(d, cmap="RdBu", vmin=-lim, vmax=lim, origin="lower", aspect="auto")
    ax.set_xticks(range(a1.n), [f"{v:.3g}" for v in a1.values], rotation=45, fontsize=7)
    ax.set_yticks(range(a0.n), [f"{v:.3g}" for v in a0.values], fontsize=7)
    ax.set_xlabel(a1.label + (" (log)" if a1.log else ""))
    ax.set_ylabel(a0.label + (" (log)" if a0.log else ""))
    if a0.n * a1.n <= 144:
        for i, j in itertools.product(range(a0.n), range(a1.n)):
            if np.isfinite(d[i, j]):
                ax.text(j, i, f"{d[i, j]:.2f}", ha="center", va="center", fontsize=6)
    fig.colorbar(im, label=f"final reward: {a} - {b}")
    extra = " (mean over further axes)" if len(res.axes) > 2 else ""
    ax.set_title(f"{res.system.name}: {a} minus {b}{extra}; blank: no run launched", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_reports(res: SweepResult, out: Path, options: dict | None = None, model: str | None = None) -> str:
    """runs.csv, summary.md/csv and the figures under ``out``; returns the summary markdown."""
    out.mkdir(parents=True, exist_ok=True)
    write_runs_csv(res, out / "runs.csv")
    md = report.write_table(summary_rows(res), out / "summary", "per grid point (tasks x seeds pooled)")
    md = "\n".join(header_lines(res, options, model)) + md
    (out / "summary.md").write_text(md)
    for k, a in enumerate(res.axes):
        name = slug(a.label)
        if any(res.adaptive.values()):
            plot_gains(res, k, out / f"gains_vs_{name}.png")
        plot_reward(res, k, out / f"reward_vs_{name}.png")
    if len(res.axes) >= 2 and "OCCAM" in res.runs and "Nominal" in res.runs:
        plot_difference(res, out / "occam_minus_nominal.png")
    return md


# ---------------------------------------------------------------------------------------
# the command
def _option_value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    from sims import SYSTEMS

    p.add_argument("--system", required=True, choices=sorted(SYSTEMS), metavar="SYSTEM",
                   help=f"one of {', '.join(sorted(SYSTEMS))}")
    p.add_argument("--param", action="append", default=[], metavar="NAME=LO:HI:N[:log]",
                   help="a swept parameter (repeat for a grid): LO:HI:N linear, LO:HI:N:log, or V1,V2,...; "
                        "A+B=... sweeps A and B together")
    p.add_argument("--base", default=None, metavar="NAME=V,...",
                   help="fixed values for unswept parameters (default: the system's nominal parameters)")
    p.add_argument("--tasks", default=None, help="task indices: 'all' (default: the system's test tasks), "
                                                 "'0:3' or '0,2,5' (benchmarks: random tasks, default 0)")
    p.add_argument("--eval-seeds", default=None, help="evaluation seeds, '0,1,2' or '0:3' (default: the config's)")
    p.add_argument("--trials", type=int, default=None, help="trials per run (default: the config's)")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help="comma-separated: OCCAM, OCCAM (context-only), OCCAM (no-meta), OCCAM + refine, Nominal, "
                        "and the system's baseline variants (e.g. L1-adaptive); default OCCAM,Nominal")
    p.add_argument("--name", default=None, help="output folder name under sweeps/ (default: from the ranges)")
    p.add_argument("--results", default="results", help="results root (models under <results>/<system>/models/)")
    p.add_argument("--n-tasks", type=int, default=None, help="use the models of <results>/<system>_<N>tasks/")
    p.add_argument("--train-seed", type=int, default=None, help="which trained model (default: the config's first)")
    p.add_argument("--system-option", action="append", default=[], metavar="KEY=VALUE",
                   help="system option on top of the config's (e.g. backend=analytic for the quadrotor)")
    p.add_argument("--smoke", action="store_true", help="the smoke config (its search settings, seeds, trials)")
    p.add_argument("--allow-outside", action="store_true", help="allow values outside the full parameter box")
    p.add_argument("--max-gb", type=float, default=DEFAULT_MAX_GB,
                   help=f"refuse sweeps whose memory estimate exceeds this (default {DEFAULT_MAX_GB:g} GiB)")
    p.add_argument("--chunk", type=int, default=256, help="runs per chunk (progress and resumable writes)")
    p.add_argument("--fresh", action="store_true", help="delete this sweep's folder first")
    p.add_argument("--no-progress", action="store_true")
    return p


def parser() -> argparse.ArgumentParser:
    return add_arguments(argparse.ArgumentParser(prog="python -m experiments.sweep", description=__doc__,
                                                 formatter_class=argparse.RawDescriptionHelpFormatter))


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``sweep`` on another command's subparsers; dispatch with :func:`run`."""
    return add_arguments(subparsers.add_parser("sweep", help="batch sweep over parameter ranges",
                                               description=__doc__,
                                               formatter_class=argparse.RawDescriptionHelpFormatter))


def default_name(axes: list[Axis]) -> str:
    def one(a: Axis) -> str:
        return f"{a.label}_{min(a.values):g}-{max(a.values):g}x{a.n}{'log' if a.log else ''}"

    return slug("__".join(one(a) for a in axes))


def build_methods(names: list[str], cfg, root: Path, system) -> tuple[dict[str, MethodSpec], str | None]:
    """name -> MethodSpec: learned methods from the trained model of ``cfg.train_seeds[0]`` (as the
    pipeline's eval stage builds them), Nominal and the system's baseline variants (fixed gains)."""
    from occam_jax import adapters

    fixed = {"Nominal": system, **system.baseline_variants()}
    learned = ("OCCAM", "OCCAM (no-meta)", "OCCAM (context-only)", "OCCAM + refine", "OCCAM (NLL loss)",
               "OCCAM (MSE loss)")
    unknown = [n for n in names if n not in fixed and n not in learned]
    if unknown:
        raise SweepError(f"unknown method(s) {unknown}; valid: {', '.join(list(learned) + list(fixed))}")
    out, model = {}, None
    if any(n in learned for n in names):
        from experiments import run as pipeline

        model = str(pipeline.model_dir(root, cfg.train_seeds[0]))
        if not (Path(model) / "model.json").exists():
            raise FileNotFoundError(f"no trained model at {model}; train one with `python -m experiments.run all "
                                    f"--system {system.name} --results {root.parent}` (or pass --results)")
        available = pipeline.methods(cfg, root, system, [n for n in names if n in learned])
        for n in names:
            if n in learned:
                if n not in available:
                    raise SweepError(f"method {n!r} has no trained model under {root / 'models'}")
                m = available[n]
                out[n] = MethodSpec(m.adapters[0], m.system, m.fingerprints[0], True)
    for n in names:
        if n in fixed:
            out[n] = MethodSpec(adapters.nominal(fixed[n]), fixed[n], _hash(n, fixed[n]), False)
    return {n: out[n] for n in names}, model


def run(args) -> int:
    """Run a parsed ``sweep`` command; 0 on success, 2 with a one-line error on bad input."""
    try:
        return _run(args)
    except (SweepError, ValueError, FileNotFoundError) as err:
        print(f"error: {str(err).splitlines()[0] if str(err) else type(err).__name__}", file=sys.stderr)
        return 2


def _run(args) -> int:
    from experiments.configs import get_config
    from sims import get_system

    t_start = time.time()
    cfg = get_config(args.system, smoke=args.smoke)
    options = dict(cfg.smoke_system_options or cfg.system_options) if args.smoke else dict(cfg.system_options)
    for item in args.system_option:
        if item.count("=") != 1:
            raise SweepError(f"--system-option {item!r}: expected KEY=VALUE")
        k, v = (s.strip() for s in item.split("="))
        options[k] = _option_value(v)
    try:
        system = get_system(args.system, **options)
    except TypeError as err:
        raise SweepError(f"--system-option: {err}") from None
    if not args.param:
        raise SweepError("give at least one --param NAME=LO:HI:N (valid parameters: "
                         f"{', '.join(system.params.names)})")
    axes = [parse_axis(s, system.params.names) for s in args.param]
    base = parse_base(args.base, system)
    for w in check_box(axes, base, system.params, args.allow_outside):
        print(w, file=sys.stderr)
    if args.train_seed is not None:
        cfg = cfg.scaled(train_seeds=(args.train_seed,))
    seeds = parse_indices(args.eval_seeds, "eval-seeds") if args.eval_seeds else list(cfg.seeds)
    n_trials = cfg.n_trials if args.trials is None else args.trials
    if n_trials < 1:
        raise SweepError(f"--trials must be >= 1, got {n_trials}")
    if args.chunk < 1:
        raise SweepError(f"--chunk must be >= 1, got {args.chunk}")
    last_k = min(cfg.last_k, n_trials)
    names = [n.strip() for n in args.methods.split(",") if n.strip()]
    if not names or len(set(names)) != len(names):
        raise SweepError(f"--methods {args.methods!r}: give distinct method names")
    tasks, task_ids = task_set(system, args.tasks, cfg.test_seed)
    n_points = math.prod(a.n for a in axes)
    n_runs = n_points * len(task_ids) * len(seeds)
    task_bytes = sum(x.nbytes for x in jax.tree.leaves(tasks)) // len(task_ids)
    est = estimate_bytes(system, n_runs, n_trials, min(args.chunk, n_runs), task_bytes, len(names),
                         n_bases=cfg.n_bases, n_samples=cfg.search.n_samples, hidden=sum(cfg.hidden))
    if est > args.max_gb * 2**30:
        raise SweepError(f"{n_points} points x {len(task_ids)} tasks x {len(seeds)} seeds x {len(names)} methods = "
                         f"{n_runs * len(names)} runs need ~{est / 2**30:.1f} GiB (limit {args.max_gb:g} GiB); use "
                         "fewer values or raise --max-gb (and lower --chunk)")
    root = Path(args.results) / (args.system if args.n_tasks is None else f"{args.system}_{args.n_tasks}tasks")
    out = root / "sweeps" / (args.name or default_name(axes))
    writer = jax.process_index() == 0  # one writer in a multi-process run (experiments.launch)
    if args.fresh and out.exists() and writer:
        shutil.rmtree(out)
    settings = dict(system=repr(system), axes=[dataclasses.asdict(a) for a in axes], base=base.tolist(),
                    tasks=task_ids, seeds=seeds, n_trials=n_trials, last_k=last_k, train_seed=cfg.train_seeds[0])
    if (out / "sweep.json").exists() and not args.fresh:
        old = json.loads((out / "sweep.json").read_text())
        differ = sorted(k for k in settings if json.dumps(old.get(k)) != json.dumps(settings[k]))
        if differ:
            raise SweepError(f"{out} holds a sweep with other settings ({', '.join(differ)}); pass --fresh to replace "
                             "it or --name for a new folder")
    methods, model = build_methods(names, cfg, root, system)
    if writer:
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(settings, indent=1) + "\n")
    if options.get("backend") == "analytic":
        print(f"[sweep] {system.name}: analytic rigid-body backend (not MuJoCo MJX)")
    print(f"[sweep] {system.name}: {n_points} points x {len(task_ids)} tasks x {len(seeds)} seeds = {n_runs} runs "
          f"per method, {n_trials} trials, methods {names} -> {out}")
    res = run_sweep(system, axes, base, tasks, task_ids, seeds, n_trials, methods, last_k, args.chunk, out,
                    base_fp=_hash(settings), progress=not args.no_progress and writer, reuse=not args.fresh)
    if not writer:
        return 0
    md = write_reports(res, out, options, model)
    for n in names:
        print(f"[sweep] {n}: {n_runs} runs in {res.seconds[n]:.1f} s ({res.computed[n]} chunk(s) computed)")
    print(md)
    print(f"[sweep] done in {time.time() - t_start:.1f} s -> {out}")
    return 0


def main(argv=None) -> int:
    return run(parser().parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
