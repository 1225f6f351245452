"""System-specific extra experiments run after the main evaluation.

* ``mass_drop`` (quadrotor, supp. Fig. 7 in simulation): a 5 g mass on the nominal Crazyflie,
  from the start or added half-way; position error per segment for Nominal, L1 and OCCAM (both
  scenarios in one evaluation per method, :func:`experiments.sweep.evaluate_points`).
* ``friction_sweep`` (race car, supp. Fig. 5): friction limit from 200 to 500 at nominal size and
  power on 3 tracks, a 1-D sweep (:func:`experiments.sweep.run_sweep`); OCCAM's final adapted gains
  against friction.
* ``drifting_grip`` (race car): the friction limit drifts over the laps (500, 480, 440, 380, 320,
  280, 500, 500); reward per segment for OCCAM, context-only and Nominal.
"""
from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from experiments import report, sweep
from occam_jax.evaluate import evaluate


def run(name: str, cfg, root: Path, system, methods: dict, progress: bool = True) -> None:
    """``methods``: name -> (adapters, one per training seed (one for fixed-gain methods), the system
    they run on).  The mass drop runs every training seed's OCCAM; the race car extras the first."""
    if name not in EXTRAS:
        raise ValueError(f"unknown extra experiment {name!r}; known: {sorted(EXTRAS)}")
    EXTRAS[name](cfg, root, system, methods, progress)


def mass_drop(cfg, root: Path, system, methods: dict, progress: bool = True,
              n_trials: int = 10, added: float = 0.005) -> None:
    """Two scenarios (the 5 g from the start; added half-way) as two points of one sweep evaluation,
    the second with a parameter schedule: Nominal and L1 once, OCCAM once per training seed (the
    table gives their mean and each seed's position error)."""
    task = jax.tree.map(lambda x: np.asarray(x)[:1], system.test_tasks())
    base = sweep.parse_base(None, system).astype(np.float32)
    heavy = base.copy()
    heavy[system.params.names.index("mass")] += added
    half = n_trials // 2
    labels = ("5 g from the start", "5 g added half-way")
    starts = np.stack([heavy, base])
    schedules = np.stack([np.repeat(heavy[None], n_trials, 0),
                          np.concatenate([np.repeat(base[None], half, 0), np.repeat(heavy[None], n_trials - half, 0)])])

    def run_one(adapter, method_system, name):
        spec = sweep.MethodSpec(adapter, method_system)
        return sweep.evaluate_points(spec, starts, task, list(cfg.seeds[:3]), n_trials, schedules=schedules,
                                     progress=progress, desc=f"mass drop: {name}")[0]

    runs = {}
    for name in ("Nominal", "L1-adaptive", "OCCAM"):
        adapters, method_system = methods[name]
        runs[name] = [run_one(a, method_system, name) for a in (adapters if name == "OCCAM" else adapters[:1])]
    plt = report._plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    rows = []
    t = cfg.x_per_trial * np.arange(1, n_trials + 1)
    for i, (ax, label) in enumerate(zip(axes, labels)):
        for name, eps in runs.items():
            errs = [np.where(ep.alive[i] & ~ep.crashed[i], ep.metrics[i, ..., 0], np.nan) for ep in eps]  # (S, T) each
            with np.errstate(all="ignore"):
                ax.plot(t, np.nanmean(np.concatenate(errs), 0), marker="o", label=name)
                last = [np.nanmean(e[:, -3:]) for e in errs]
                rewards = [np.mean(report.trial_rewards(ep)[i][:, -3:]) for ep in eps]  # crash = 0
            rows.append(dict(scenario=label, method=name,
                             **{"mean pos. error, last 3 segments (m)": f"{np.mean(last):.3f}",
                                "per training seed (m)": " / ".join(f"{v:.3f}" for v in last) if len(eps) > 1 else "-",
                                "reward, last 3 segments": f"{np.mean(rewards):.3f}",
                                "crash %": f"{100 * np.mean([ep.crashed[i].any(-1).mean() for ep in eps]):.0f}"}))
        if label.endswith("half-way"):
            ax.axvline(cfg.x_per_trial * half, color="k", ls="--", lw=0.8)
        ax.set_title(label)
        ax.set_xlabel(cfg.x_label)
    axes[0].set_ylabel("mean position error per segment (m)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(root / "mass_drop.png", dpi=120)
    plt.close(fig)
    print(report.write_table(rows, root / "mass_drop", "quadrotor: 5 g mass on the nominal Crazyflie (supp. Fig. 7)"))


SWEPT_FRICTION = (200.0, 210.0, 240.0, 300.0, 400.0, 460.0, 480.0, 500.0)
GRIP_PER_LAP = (500.0, 480.0, 440.0, 380.0, 320.0, 280.0, 500.0, 500.0)


def _car_tracks(system, n: int):
    return jax.tree.map(lambda x: x[:n], system.test_tasks())


def friction_sweep(cfg, root: Path, system, methods: dict, progress: bool = True) -> None:
    """The sweep command's engine on the friction values of supp. Fig. 5, 3 tracks, OCCAM only; the
    full sweep output also goes to ``sweeps/friction_sweep/``."""
    axis = sweep.Axis("friction_limit", (system.params.names.index("friction_limit"),), SWEPT_FRICTION)
    res = sweep.run_sweep(system, [axis], sweep.parse_base(None, system), _car_tracks(system, 3), [0, 1, 2], list(cfg.seeds),
                          cfg.n_trials, {"OCCAM": sweep.MethodSpec(methods["OCCAM"][0][0], methods["OCCAM"][1])}, cfg.last_k,
                          progress=progress)
    sweep.write_reports(res, root / "sweeps" / "friction_sweep")
    sweep.plot_gains(res, 0, root / "friction_sweep.png",
                     "race car: OCCAM's final gains vs friction (dashed: nominal, shaded: training range)")
    r = res.runs["OCCAM"]
    mean = sweep.point_stats(r)[3]
    ok = (r["launched"] & ~r["crashed"]).reshape(len(SWEPT_FRICTION), -1)
    rows = [dict(friction=mu, **{g: f"{mean[i, j]:.3g}" for j, g in enumerate(system.gain_names)},
                 **{"runs without crash": int(ok[i].sum())}) for i, mu in enumerate(SWEPT_FRICTION)]
    print(report.write_table(rows, root / "friction_sweep", "race car: final adapted gains vs friction (supp. Fig. 5)"))


def drifting_grip(cfg, root: Path, system, methods: dict, progress: bool = True,
                  segments_per_lap: int = 4) -> None:
    from sims.racecar import NOMINAL_PARAMS

    base = np.asarray(NOMINAL_PARAMS, np.float32)
    schedule = np.stack([np.concatenate([base[:2], [mu]]) for mu in GRIP_PER_LAP for _ in range(segments_per_lap)])
    n_trials = schedule.shape[0]
    start = schedule[0]
    tasks = _car_tracks(system, 1)
    plt = report._plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    rows = []
    for name in ("OCCAM", "OCCAM (context-only)", "Nominal"):
        (adapter, *_), method_system = methods[name]
        ep = evaluate(method_system, adapter, start[None].astype(np.float32), tasks, list(cfg.seeds),
                      n_trials, progress=progress, desc=f"drifting grip: {name}",
                      param_schedules=schedule[None].astype(np.float32))
        r = report.trial_rewards(ep)[0]  # (S, T)
        ax.plot(np.arange(1, n_trials + 1) / segments_per_lap, r.mean(0), marker=".", label=name)
        rows.append(dict(method=name, **{"mean reward per segment": f"{r.mean():.3f}",
                                         "crash %": f"{100 * ep.crashed.any(-1).mean():.0f}"}))
    ax2 = ax.twinx()
    ax2.step(np.arange(1, n_trials + 1) / segments_per_lap, schedule[:, 2], "k--", where="post", lw=0.8)
    ax2.set_ylabel("friction limit (dashed)")
    ax.set_xlabel("laps driven")
    ax.set_ylabel("reward per segment")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(root / "drifting_grip.png", dpi=120)
    plt.close(fig)
    print(report.write_table(rows, root / "drifting_grip", "race car: drifting grip over the laps"))


EXTRAS = {"mass_drop": mass_drop, "friction_sweep": friction_sweep, "drifting_grip": drifting_grip}
