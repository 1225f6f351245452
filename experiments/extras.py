"""System-specific extra experiments run after the main evaluation.

* ``mass_drop`` (quadrotor, supp. Fig. 7 in simulation): a 5 g mass on the nominal Crazyflie,
  from the start or added half-way; position error per segment for Nominal, L1 and OCCAM.
"""
from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from experiments import report
from occam_jax.evaluate import evaluate

CRAZYFLIE = (0.03, 1.43e-5, 1.43e-5, 2.89e-5, 2.3e-8)


def run(name: str, cfg, root: Path, system, methods: dict, scalers, progress: bool = True) -> None:
    if name not in EXTRAS:
        raise ValueError(f"unknown extra experiment {name!r}; known: {sorted(EXTRAS)}")
    EXTRAS[name](cfg, root, system, methods, scalers, progress)


def mass_drop(cfg, root: Path, system, methods: dict, scalers, progress: bool = True,
              n_trials: int = 10, added: float = 0.005) -> None:
    from sims.quadrotor import fixed_test_tasks

    task = jax.tree.map(lambda x: np.asarray(x)[:1], fixed_test_tasks())
    base = np.asarray(CRAZYFLIE, np.float32)
    heavy = base.copy()
    heavy[0] += added
    half = n_trials // 2
    scenarios = {
        "5 g from the start": (heavy, np.repeat(heavy[None], n_trials, 0)),
        "5 g added half-way": (base, np.concatenate([np.repeat(base[None], half, 0),
                                                     np.repeat(heavy[None], n_trials - half, 0)])),
    }
    plt = report._plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    rows = []
    for ax, (label, (start, schedule)) in zip(axes, scenarios.items()):
        for name in ("Nominal", "L1-adaptive", "OCCAM"):
            adapter, method_system = methods[name]
            ep = evaluate(method_system, adapter, scalers, start[None], task, list(cfg.seeds[:3]), n_trials,
                          progress=progress, desc=f"mass drop: {name}", param_schedules=schedule[None])
            ok = ep.alive & ~ep.crashed
            err = np.where(ok, ep.metrics[..., 0], np.nan)[0]  # (S, T)
            t = cfg.x_per_trial * np.arange(1, n_trials + 1)
            with np.errstate(all="ignore"):
                ax.plot(t, np.nanmean(err, 0), marker="o", label=name)
                rows.append(dict(scenario=label, method=name,
                                 **{"mean pos. error, last 3 segments (m)": f"{np.nanmean(err[:, -3:]):.3f}",
                                    "crash %": f"{100 * ep.crashed.any(-1).mean():.0f}"}))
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


EXTRAS = {"mass_drop": mass_drop}
