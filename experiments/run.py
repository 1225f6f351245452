"""The pipeline: ``python -m experiments.run {dataset,train,eval,all} --system NAME``.

Everything goes under ``results/<system>/``: ``dataset/`` (resumable chunks + dataset.npz),
``train_ckpt/`` (orbax, resumable), ``model/`` (OCCAM), ``model_phase1/`` (for no-meta),
``model_nll/`` (the ALPaCA-loss variant), ``eval/<method>.npz`` (one file per finished method, so
an interrupted evaluation resumes), ``table.md``/``table.csv``, ``search.md``/``search.csv``,
``loss_comparison.md`` and the PNG figures.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import re
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import extras, report, testsets
from experiments.configs import ExperimentConfig, get_config
from occam_jax import checkpoint, dataset
from occam_jax.adapters import NominalAdapter, OccamAdapter
from occam_jax.evaluate import Episode, evaluate
from occam_jax.model import ModelConfig, fit_scalers, init_model, reset_priors
from occam_jax.train import fit, n_validation_tasks, prepare, split_tasks
from sims import get_system


def system_of(cfg: ExperimentConfig):
    return get_system(cfg.system, **dict(cfg.system_options))


# ---------------------------------------------------------------------------------------
def stage_dataset(cfg: ExperimentConfig, root: Path, progress: bool = True) -> Path:
    system = system_of(cfg)
    t0 = time.time()
    path = dataset.generate(system, root / "dataset", cfg.n_tasks, cfg.points_per_task, cfg.dataset_seed,
                            cfg.chunk_tasks, progress)
    data = dataset.load(path, system)
    print(f"[dataset] {system.name}: {data['gains'].shape[0]} tasks x {data['gains'].shape[1]} points, "
          f"{data['valid'].mean():.1%} valid, {time.time() - t0:.1f} s -> {path}")
    return path


def stage_train(cfg: ExperimentConfig, root: Path, progress: bool = True, phase2_loss: str | None = None) -> Path:
    """Train OCCAM (or, with ``phase2_loss='nll'``, the ALPaCA-loss variant) from the dataset."""
    system = system_of(cfg)
    data = dataset.load(root / "dataset", system)
    tcfg = cfg.train if phase2_loss is None else dataclasses.replace(cfg.train, phase2_loss=phase2_loss)
    n_train = data["valid"].shape[0] - n_validation_tasks(data["valid"].shape[0], tcfg.val_fraction)
    fit_on = {k: v[:n_train][data["valid"][:n_train]] for k, v in data.items() if k in ("metrics", "history", "task")}
    scalers = fit_scalers(system, system.invert(jnp.asarray(fit_on["metrics"])), fit_on["history"], fit_on["task"])
    suffix = "" if tcfg.phase2_loss == "mse" else f"_{tcfg.phase2_loss}"
    model = init_model(ModelConfig.for_system(system, **cfg.model_sizes()), scalers, jax.random.PRNGKey(tcfg.seed))
    train, val = split_tasks(prepare(system, data, scalers), tcfg.val_fraction)
    t0 = time.time()
    final, phase1, log = fit(model, train, val, tcfg, ckpt_dir=root / f"train_ckpt{suffix}", progress=progress)
    extra = dict(system=system.name, train=dataclasses.asdict(tcfg), log=log)
    out = checkpoint.save_model(root / f"model{suffix}", final, extra)
    if suffix == "":
        checkpoint.save_model(root / "model_phase1", phase1, extra)
    (root / f"train_log{suffix}.json").write_text(json.dumps(log, indent=1))
    report.plot_training(log, root / f"training{suffix}.png", f"{system.name}: meta-training ({tcfg.phase2_loss})")
    last = log[-1]
    print(f"[train] {system.name} ({tcfg.phase2_loss}): {time.time() - t0:.1f} s, val filter MSE "
          f"{last['filter_mse']:.4f}, unseen {last['filter_unseen_mse']:.4f} -> {out}")
    return out


# ---------------------------------------------------------------------------------------
def test_set(cfg: ExperimentConfig, system):
    """Out-of-distribution parameters (every dimension outside the training box) and tasks."""
    return testsets.build(cfg, system)


def refine_search(cfg: ExperimentConfig):
    """Random search + gradient refinement at the same model-evaluation budget as random search.

    Cost model: one refinement step of one point = forward + backward ~ 3 forward evaluations,
    plus one final re-score; the uniform sample count shrinks by that amount.
    """
    top_k, steps = 8, 10
    cost = top_k * (3 * steps + 1)
    return dataclasses.replace(cfg.search, n_samples=cfg.search.n_samples - cost, refine_top_k=top_k,
                               refine_steps=steps)


def methods(cfg: ExperimentConfig, root: Path, system) -> dict:
    """name -> (adapter, system it runs on), for every method whose model exists."""
    model = checkpoint.load_model(root / "model")
    phase1 = checkpoint.load_model(root / "model_phase1")

    def occam(m, search=cfg.search, **kw):
        return OccamAdapter(m, search, n_replay=cfg.n_replay, replay_size=32 if cfg.n_replay else 0,
                            first_gains=first_gains(cfg, system), **kw), system

    out = {
        "OCCAM": occam(model),
        "OCCAM (no-meta)": occam(reset_priors(phase1)),
        "OCCAM (context-only)": occam(model, adapt=False),
        "OCCAM + refine": occam(model, search=refine_search(cfg)),
    }
    if (root / "model_nll" / "model.json").exists():
        out["OCCAM (NLL loss)"] = occam(checkpoint.load_model(root / "model_nll"))
    if is_robot(system):  # the fixed-gain baselines
        nominal = NominalAdapter(nominal_unit(system))
        out["Nominal"] = (nominal, system)
        if system.name == "quadrotor":  # L1-adaptive = nominal gains on the L1-augmented controller
            out["L1-adaptive"] = (nominal, get_system(cfg.system, **{**dict(cfg.system_options), "controller": "l1"}))
    return out


def nominal_unit(system):
    """The system's nominal gains in the normalised box, (G,)."""
    return system.gains.normalise(jnp.asarray(system.nominal_gains, jnp.float32))


def first_gains(cfg: ExperimentConfig, system):
    """The normalised nominal gains if the config warm-starts OCCAM with them at trial 0, else None."""
    return nominal_unit(system) if cfg.warm_start else None


def is_robot(system) -> bool:
    return system.name not in ("branin", "hartmann")


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def save_episode(path: Path, ep: Episode) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **ep._asdict())
    tmp.replace(path)


def load_episode(path: Path) -> Episode:
    with np.load(path) as f:
        return Episode(**{k: f[k] for k in Episode._fields})


def stage_eval(cfg: ExperimentConfig, root: Path, progress: bool = True, only: list[str] | None = None) -> dict:
    system = system_of(cfg)
    model = checkpoint.load_model(root / "model")
    params, tasks = test_set(cfg, system)
    out_dir = root / "eval"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "test_params.json").write_text(json.dumps(dict(names=system.params.names, params=params.tolist())))
    results = {}
    for name, (adapter, method_system) in methods(cfg, root, system).items():
        if only and name not in only:
            continue
        path = out_dir / f"{slug(name)}.npz"
        if path.exists():
            results[name] = load_episode(path)
            continue
        t0 = time.time()
        ep = evaluate(method_system, adapter, model.scalers, params, tasks, list(cfg.seeds), cfg.n_trials,
                      progress=progress, desc=name)
        save_episode(path, ep)
        results[name] = ep
        print(f"[eval] {name}: {params.shape[0]} x {len(cfg.seeds)} runs x {cfg.n_trials} trials, "
              f"{time.time() - t0:.1f} s")
    if is_robot(system):
        write_robot_reports(cfg, root, system, results, params)
        for extra in cfg.extras if not only else ():
            extras.run(extra, cfg, root, system, methods(cfg, root, system), model.scalers, progress)
    else:
        write_reports(cfg, root, system, results)
    return results


def write_robot_reports(cfg: ExperimentConfig, root: Path, system, results: dict, params) -> None:
    main = {k: v for k, v in results.items() if k != "OCCAM + refine"}
    md = report.write_table(report.robot_rows(main, cfg.last_k), root / "table",
                            f"{system.name}: out-of-distribution test set, {len(cfg.seeds)} seeds")
    if "OCCAM" in results and "OCCAM + refine" in results:
        report.write_table(report.robot_rows({k: results[k] for k in ("OCCAM", "OCCAM + refine")}, cfg.last_k),
                           root / "search", f"{system.name}: random search vs + gradient refinement (equal budget)")
    report.plot_reward_curve(main, root / "reward_curve.png", cfg.x_per_trial, cfg.x_label,
                             f"{system.name}: reward minus Nominal (out of distribution)")
    report.plot_raw_metrics(main, system.metric_names, root / "raw_metrics.png", cfg.x_per_trial, cfg.x_label,
                            f"{system.name}: raw metrics of runs not crashed")
    name = system.params.names[cfg.embed_param]
    if "OCCAM" in results:
        report.plot_weight_embedding(results["OCCAM"], params, cfg.embed_param, name, root / "weight_embedding.png",
                                     f"{system.name}: adapted basis weights (PCA), coloured by {name}")
    print(md)


def write_reports(cfg: ExperimentConfig, root: Path, system, results: dict) -> None:
    main = [m for m in ("OCCAM", "OCCAM (no-meta)", "OCCAM (context-only)") if m in results]
    md = report.write_table(report.benchmark_rows(system.name, {m: results[m] for m in main}, cfg.last_k),
                            root / "table", f"{system.name}: supp. Table 10 rows")
    search_rows = report.benchmark_rows(system.name, {m: results[m] for m in ("OCCAM", "OCCAM + refine")
                                                      if m in results}, cfg.last_k)
    report.write_table(search_rows, root / "search", f"{system.name}: random search vs + gradient refinement "
                                                      "(equal model-evaluation budget)")
    if "OCCAM (NLL loss)" in results:
        report.write_table(report.benchmark_rows(system.name, {m: results[m] for m in ("OCCAM", "OCCAM (NLL loss)")},
                                                 cfg.last_k), root / "loss_comparison",
                           f"{system.name}: phase-2 loss, filter-then-predict MSE vs ALPaCA NLL")
    report.plot_best_so_far(system.name, results, root / "best_per_trial.png")
    print(md)


# ---------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stage", choices=["dataset", "train", "train-nll", "eval", "all"])
    ap.add_argument("--system", default="branin")
    ap.add_argument("--results", default="results", help="results root folder (default: results)")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, for a quick check")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="delete this system's results first")
    ap.add_argument("--n-tasks", type=int, default=None,
                    help="dataset size in tasks instead of the config's (e.g. 1500, the paper's, for the "
                         "quadruped); results go to <results>/<system>_<N>tasks/")
    ap.add_argument("--only", default=None, help="eval: comma-separated method names to run (default: all)")
    args = ap.parse_args(argv)
    try:
        cfg = get_config(args.system, smoke=args.smoke)
        if args.n_tasks is not None:
            if args.n_tasks < 20:
                raise ValueError(f"--n-tasks must be >= 20 (training holds out 5% of the tasks), got {args.n_tasks}")
            cfg = cfg.scaled(n_tasks=args.n_tasks)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    root = Path(args.results) / (args.system if args.n_tasks is None else f"{args.system}_{args.n_tasks}tasks")
    if args.fresh and root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    stages = ["dataset", "train", "eval"] if args.stage == "all" else [args.stage]
    try:
        for stage in stages:
            if stage == "dataset":
                stage_dataset(cfg, root, progress)
            elif stage == "train":
                stage_train(cfg, root, progress)
            elif stage == "train-nll":
                stage_train(cfg, root, progress, phase2_loss="nll")
            else:
                stage_eval(cfg, root, progress, only=args.only.split(",") if args.only else None)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
