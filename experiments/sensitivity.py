"""Sensitivity of OCCAM to the uncertainty-weight schedule beta_t = beta0 + t * beta_step and,
on the robots, to the survival weight (the reward a crash is taken to cost, ``SearchConfig``).

The paper does not give its schedule, so we choose it here on *in-distribution validation*
parameters (drawn from the training box with their own seed, never the test set) and report
the test-set numbers beside them for transparency.  Writes results/<system>/sensitivity.{md,csv}.

    python -m experiments.sensitivity --system branin
    python -m experiments.sensitivity --system racecar --schedules=-1:-3:0,-1:-3:5   # b0:b_last[:w_s]
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import numpy as np

from experiments import report
from experiments.configs import get_config
from experiments.run import model_dir, system_of, test_set
from occam_jax import adapters, checkpoint
from occam_jax.evaluate import compile_count, evaluate

BETA0 = (0.0, 0.5, 1.0, 2.0)
BETA_END = (0.0, -0.5, -1.0)
# Robots: a crash ends the run, so the grid leans risk-averse (beta < 0 penalises uncertainty)
# and values survival (third entry: survival weight in reward units).
ROBOT_SCHEDULES = ((-0.5, -0.5, 0.0), (-0.5, -0.5, 3.0), (-0.5, -0.5, 10.0), (0.0, -1.0, 10.0),
                   (-1.0, -3.0, 10.0), (-1.0, -3.0, 20.0))


def robot_score(ep, last_k: int) -> tuple[str, float]:
    """("mean ± std (crash %)", mean) of the final reward over launched runs, crashes counted as 0."""
    r = report.trial_rewards(ep)[ep.launched][:, -last_k:].mean(-1)
    crash = 100 * ep.crashed[ep.launched].any(-1).mean()
    return f"{r.mean():.3f} ± {r.std():.3f} ({crash:.0f}% crash)", float(r.mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.sensitivity")
    ap.add_argument("--system", default="branin")
    ap.add_argument("--results", default="results")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--schedules", default=None,
                    help="'b0:b1[:w_s],...' instead of the default grid (w_s: survival weight, default the config's)")
    ap.add_argument("--warm-start", action="store_true", help="trial 0 runs the nominal gains (ExperimentConfig.warm_start)")
    ap.add_argument("--validation-only", action="store_true", help="skip the test-set columns (faster)")
    args = ap.parse_args(argv)
    cfg = get_config(args.system)
    if args.warm_start:
        cfg = cfg.scaled(warm_start=True)
    root = Path(args.results) / args.system
    system = system_of(cfg)
    model = checkpoint.load_model(model_dir(root, cfg.train_seeds[0]))
    robot = system.is_robot
    n_val = 64 if robot else cfg.n_test  # robots: one task per vector, so more vectors
    val_params = np.asarray(system.params.sample_train(jax.random.PRNGKey(999), (n_val,)))
    val_tasks = jax.vmap(system.sample_task)(jax.random.split(jax.random.PRNGKey(998), n_val))
    test_params, test_tasks = test_set(cfg, system)
    seeds = list(range(100, 100 + args.seeds))
    warm = adapters.nominal(system).gains_unit if cfg.warm_start else None
    scale = report.BENCH_SCALE.get(system.name, 1.0)
    schedules = ROBOT_SCHEDULES if robot else [(b0, b1) for b0 in BETA0 for b1 in BETA_END]
    if args.schedules:
        schedules = [tuple(float(v) for v in item.split(":")) for item in args.schedules.split(",")]
    sets = dict(validation=(val_params, val_tasks))
    if not args.validation_only:
        sets["test"] = (test_params, test_tasks)
    rows = []
    for b0, b1, *rest in schedules:
        w_s = rest[0] if rest else cfg.search.survival_weight
        step = (b1 - b0) / max(cfg.n_trials - 1, 1)
        adapter = adapters.occam(model, dataclasses.replace(cfg.search, beta0=b0, beta_step=step, survival_weight=w_s),
                                 first_gains=warm)
        row = dict(beta0=b0, beta_last=b1, survival_weight=w_s)
        for name, (p, t) in sets.items():
            ep = evaluate(system, adapter, p, t, seeds, cfg.n_trials, progress=False)
            if robot:  # higher is better
                row[f"{name} final reward"], mean = robot_score(ep, cfg.last_k)
                row[f"_{name}"] = -mean
            else:  # lower is better: raw value over the last trials
                final = ep.metrics[..., -cfg.last_k:, 0].mean(-1) * scale
                row[f"{name} last-{cfg.last_k}"] = f"{final.mean():.3g} ± {final.std():.3g}"
                row[f"_{name}"] = float(final.mean())
        rows.append(row)
        print(row)
    best = min(rows, key=lambda r: r["_validation"])
    if robot:  # the fixed nominal gains, for reference (not a candidate)
        nominal = adapters.nominal(system)
        ref = dict(beta0="Nominal", beta_last="-", survival_weight="-")
        for name, (p, t) in sets.items():
            ep = evaluate(system, nominal, p, t, seeds, cfg.n_trials, progress=False)
            ref[f"{name} final reward"] = robot_score(ep, cfg.last_k)[0]
        ref["_validation"] = ref["_test"] = 0.0
        rows.append(ref)
    for r in rows:
        r["chosen"] = "<-" if r is best else ""
        r.pop("_validation"), r.pop("_test", None)
    md = report.write_table(rows, root / "sensitivity",
                            f"{system.name}: beta schedule (linear beta0 -> beta_last over {cfg.n_trials} trials) "
                            f"and survival weight, chosen on validation")
    print(md)
    print(f"[sensitivity] {len(schedules)} settings x {len(sets)} sets: {compile_count()} compiled evaluation programs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
