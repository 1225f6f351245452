"""The pipeline: ``python -m experiments.run {dataset,train,train-nll,train-baselines,eval,eval-ood,all,paper,
normaliser,sweep} --system NAME``.

Everything goes under ``<results>/<system>/``: ``dataset/`` (resumable chunks + dataset.npz),
``train/`` (orbax training checkpoints, resumable), ``models/seed_<k>/{model,model_phase1,reptile,fpacoh}`` (one
trained model per training seed; ``model_nll`` for the ALPaCA-loss variant, ``model_cal`` the MSE model with
its uncertainty calibrated on the validation tasks), ``eval/<method>/``
(one file per finished method and training seed, so an interrupted evaluation resumes),
``table.md``/``table.csv``, ``search.md``/``search.csv`` and the PNG figures.  An evaluation on another
test set than the protocol's (``--test-set NAME``, or ``eval-ood`` of a paper folder) writes the same
files under ``<folder>/<test set>/`` with the folder's models.

Every stage's output records a fingerprint of what made it.  A dataset or a training checkpoint
made from other inputs is never resumed silently: the stage stops with one line naming the
folder and the fix (``--fresh``).  Evaluation files of another model or setting are recomputed.
"""
from __future__ import annotations

import argparse
import dataclasses
import fcntl
import hashlib
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from experiments import baselines, extras, report
from experiments.configs import (PAPER_MINUTES, PAPER_ROWS, PAPER_TRIALS, PROTOCOLS, ExperimentConfig, get_config,
                                model_kind, with_system_options)
from occam_jax import adapters, checkpoint, dataset, distributed
from occam_jax.baselines.lkgp import lk_gp
from occam_jax.evaluate import Episode, evaluate
from occam_jax.model import ModelConfig
from sims import SYSTEMS, get_system


def system_of(cfg: ExperimentConfig):
    return get_system(cfg.system, **dict(cfg.system_options))


def fingerprint(*parts) -> str:
    """A short hash of ``parts`` (configs, upstream fingerprints, ...)."""
    return hashlib.sha256(json.dumps([repr(p) for p in parts]).encode()).hexdigest()[:16]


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


def model_dir(root: Path, seed: int, kind: str = "model") -> Path:
    return root / "models" / f"seed_{seed}" / kind


def train_fingerprint(cfg: ExperimentConfig, root: Path, phase2_loss: str) -> str:
    return fingerprint(dataset.fingerprint(root / "dataset"), cfg.train, cfg.model_sizes(), phase2_loss)


def stage_train(cfg: ExperimentConfig, root: Path, progress: bool = True, phase2_loss: str | None = None) -> list:
    """Train OCCAM for every training seed of ``cfg`` in one seed-vmapped program (or, with
    ``phase2_loss='nll'``, the ALPaCA-loss variant)."""
    from occam_jax.train import calibrate_uncertainty, fit_seeds, prepare, split_tasks

    system = system_of(cfg)
    data = dataset.load(root / "dataset", system)
    tcfg = cfg.train if phase2_loss is None else dataclasses.replace(cfg.train, phase2_loss=phase2_loss)
    kind = model_kind(tcfg.phase2_loss)
    mcfg = ModelConfig.for_system(system, **cfg.model_sizes())
    fp = train_fingerprint(cfg, root, tcfg.phase2_loss)
    t0 = time.time()
    trained = fit_seeds(system, mcfg, tcfg, data, list(cfg.train_seeds), root / kind.replace("model", "train"), fp,
                        progress=progress)
    outs = []
    for seed, (final, phase1, log) in zip(cfg.train_seeds, trained):  # every process saves; process 0 writes
        extra = dict(system=system.name, train=dataclasses.asdict(tcfg), seed=seed, log=log)
        outs.append(checkpoint.save_model(model_dir(root, seed, kind), final, extra, fingerprint=fp))
        if kind == "model":
            checkpoint.save_model(model_dir(root, seed, "model_phase1"), phase1, extra, fingerprint=fp)
            val = split_tasks(prepare(system, data, final.scalers), tcfg.val_fraction)[1]
            calibrated, factor = calibrate_uncertainty(final, val)
            checkpoint.save_model(model_dir(root, seed, "model_cal"), calibrated,
                                  dict(extra, uncertainty_scale=factor), fingerprint=fp)
            if distributed.is_main():
                print(f"[train] {system.name} seed {seed}: uncertainty scale {factor:.3g} on the validation tasks "
                      f"-> {model_dir(root, seed, 'model_cal')}")
        if not distributed.is_main():
            continue
        report.plot_training(log, model_dir(root, seed, kind.replace("model", "training") + ".png"),
                             f"{system.name}: meta-training ({tcfg.phase2_loss}), seed {seed}")
        last = log[-1]
        print(f"[train] {system.name} ({tcfg.phase2_loss}) seed {seed}: val filter MSE {last['filter_mse']:.4f}, "
              f"unseen {last['filter_unseen_mse']:.4f} -> {outs[-1]}")
    distributed.barrier("experiments.run.train")
    if distributed.is_main():
        print(f"[train] {len(outs)} seed(s) in {time.time() - t0:.1f} s")
    return outs


# ---------------------------------------------------------------------------------------
def test_set(cfg: ExperimentConfig, system, name: str | None = None):
    """The evaluation set ``name`` (default the config's) of ``system``: (params (R, P), tasks)."""
    return system.test_set(name or cfg.test_set, jax.random.PRNGKey(cfg.test_seed), cfg.n_test)


def refine_search(cfg: ExperimentConfig):
    """Random search + gradient refinement at the same model-evaluation budget as random search.

    Cost model: one refinement step of one point = forward + backward ~ 3 forward evaluations,
    plus one final re-score; the uniform sample count shrinks by that amount.
    """
    top_k, steps = 8, 10
    cost = top_k * (3 * steps + 1)
    return dataclasses.replace(cfg.search, n_samples=cfg.search.n_samples - cost, refine_top_k=top_k,
                               refine_steps=steps)


@dataclasses.dataclass(frozen=True)
class Method:
    """One row of the tables: an adapter per training seed (one for fixed-gain baselines), the
    system it runs on, and the fingerprint of what defines it."""

    adapters: tuple
    system: object
    fingerprints: tuple


def method_builders(cfg: ExperimentConfig, root: Path, system) -> dict[str, Callable[[], Method | None]]:
    """name -> a function building that table row's Method (None when its trained models are absent),
    for every row this config and system can have, in table order."""
    warm = adapters.nominal(system).gains_unit if cfg.warm_start else None
    opts = dict(n_replay=cfg.n_replay, first_gains=warm)

    def learned(factory, kind="model", search=cfg.search, options=opts, optional=False, **kw):
        """A row of ``factory`` adapters on the ``kind`` models; an ``optional`` row is absent
        (None) when they were not trained, the others raise load_model's error."""
        def build():
            dirs = [model_dir(root, seed, kind) for seed in cfg.train_seeds]
            if optional and not (dirs[0] / "model.json").exists():
                return None
            ads, fps = [], []
            for d in dirs:
                ads.append(factory(checkpoint.load_model(d), search, **options, **kw))
                fps.append(fingerprint(checkpoint.model_fingerprint(d), factory.__name__, search, cfg.n_replay,
                                       cfg.warm_start, kw))
            return Method(tuple(ads), system, tuple(fps))

        return build

    def baseline(b):
        def build():
            found = baselines.load_adapters(cfg, root, system, model_dir, [b]).get(b.row)
            if found is None:
                return None
            ads, fps = found
            return Method(tuple(ads), system,
                          tuple(fingerprint(fp, b.row, cfg.search_for(b.row), cfg.n_trials) for fp in fps))

        return build

    occam = cfg.occam_model()
    out = {
        "OCCAM": learned(adapters.occam, occam),
        "OCCAM (no-meta)": learned(adapters.no_meta, "model_phase1"),
        "OCCAM (context-only)": learned(adapters.context_only, occam),
        "OCCAM + refine": learned(adapters.occam, occam, search=refine_search(cfg)),
        "LK-GP": learned(lk_gp_adapter, "model_phase1", options={}, n_trials=cfg.n_trials),
        **{b.row: baseline(b) for b in baselines.baselines(cfg, system).values()},
    }
    if cfg.search.safe_mode:  # the paper's search beside the safe mode
        out["OCCAM (paper)"] = learned(adapters.occam, occam, search=cfg.search.paper())
    variant = cfg.loss_variant_row()  # OCCAM on the model of the other phase-2 loss, where trained
    out[variant] = learned(adapters.occam, model_kind(cfg.loss_variant()), search=cfg.search_for(variant),
                           optional=True)
    if system.is_robot:  # the fixed-gain baselines: nominal gains, on the system and on its controller variants
        for name, variant in {"Nominal": system, **system.baseline_variants()}.items():
            out[name] = lambda name=name, variant=variant: Method((adapters.nominal(variant),), variant,
                                                                  (fingerprint(name, variant),))
    return out


def methods(cfg: ExperimentConfig, root: Path, system, only: list[str] | None = None) -> dict[str, Method]:
    """name -> Method for every row (or every row in ``only``) whose trained models exist."""
    built = {n: build() for n, build in method_builders(cfg, root, system).items() if not only or n in only}
    return {n: m for n, m in built.items() if m is not None}


def lk_gp_adapter(phase1_model, search, n_trials: int):
    """LK-GP on the phase-1 network, with the config's candidate sizes and beta schedule."""
    return lk_gp(phase1_model, n_trials, search)


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def save_episode(path: Path, ep: Episode, fp: str) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, fingerprint=np.asarray(fp), **ep._asdict())
    tmp.replace(path)


def load_episode(path: Path, fp: str) -> Episode | None:
    """The saved episode at ``path`` if it was made with fingerprint ``fp``, else None."""
    if not path.exists():
        return None
    try:
        with np.load(path) as f:
            if "fingerprint" not in f or str(f["fingerprint"]) != fp:
                return None
            return Episode(**{k: f[k] for k in Episode._fields})
    except (OSError, ValueError, KeyError):  # a corrupt or old-format file: recompute it
        return None


def evaluate_method(cfg: ExperimentConfig, root: Path, name: str, method: Method, params, tasks, test_fp: str,
                    progress: bool) -> list[Episode]:
    """One Episode per training seed (one for fixed-gain methods), each cached under eval/<method>/."""
    out_dir = root / "eval" / slug(name)
    out_dir.mkdir(parents=True, exist_ok=True)
    eps = []
    for k, (adapter, fp) in enumerate(zip(method.adapters, method.fingerprints)):
        fp = fingerprint(fp, test_fp)
        path = out_dir / f"seed_{cfg.train_seeds[k]}.npz"
        ep = load_episode(path, fp)
        if ep is None:
            t0 = time.time()
            ep = evaluate(method.system, adapter, params, tasks, list(cfg.seeds), cfg.n_trials, progress=progress,
                          desc=f"{name} [{k + 1}/{len(method.adapters)}]")
            if distributed.is_main():
                save_episode(path, ep, fp)
            print(f"[eval] {name}, training seed {cfg.train_seeds[k]}: {params.shape[0]} x {len(cfg.seeds)} runs x "
                  f"{cfg.n_trials} trials, {time.time() - t0:.1f} s")
        eps.append(ep)
    return eps


def stage_eval(cfg: ExperimentConfig, root: Path, progress: bool = True, only: list[str] | None = None,
               out: Path | None = None, with_extras: bool | None = None) -> dict:
    """Every method (or those in ``only``) on ``cfg.test_set``, with the models under ``root``; the
    evaluation files, tables and figures go to ``out`` (default ``root``; another test set than the
    protocol's gets its own subfolder, so neither overwrites the other).  ``with_extras``: run the config's
    extra experiments (default: when every method runs on the protocol's test set)."""
    system = system_of(cfg)
    models_root, root = root, out or root
    valid = list(method_builders(cfg, root, system))
    unknown = [n for n in only or () if n not in valid]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown} for --only; valid names: {', '.join(repr(v) for v in valid)}")
    params, tasks = test_set(cfg, system)
    test_fp = fingerprint(system, cfg.test_set, cfg.test_seed, cfg.n_test, cfg.seeds, cfg.n_trials)
    (root / "eval").mkdir(parents=True, exist_ok=True)
    if distributed.is_main():
        (root / "eval" / "test_params.json").write_text(json.dumps(dict(names=system.params.names,
                                                                        params=params.tolist())))
    all_methods = methods(cfg, models_root, system, only)
    results = {}
    for name, method in all_methods.items():
        results[name] = evaluate_method(cfg, root, name, method, params, tasks, test_fp, progress)
    title = f"{system.name}: {cfg.test_set} test set, {len(cfg.seeds)} seeds x {len(cfg.train_seeds)} training seeds"
    if not distributed.is_main():  # every process evaluated its share; process 0 writes the reports
        return results
    write_provenance(cfg, root)
    if system.is_robot:
        write_robot_reports(cfg, root, system, results, params, title)
        run_extras = not only if with_extras is None else with_extras
        for extra in cfg.extras if run_extras and root == models_root else ():
            extras.run(extra, cfg, root, system, {k: (v.adapters, v.system) for k, v in all_methods.items()},
                       progress)
    else:
        write_reports(cfg, root, system, results, title)
    return results


def git(*args) -> str:
    """The output of ``git *args`` in the working directory ('' where git is unavailable)."""
    import subprocess

    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, timeout=10).stdout.strip()
    except OSError:
        return ""


def commit_state() -> tuple[str, bool]:
    """(short commit of the working tree, whether tracked files have uncommitted changes)."""
    return git("rev-parse", "--short", "HEAD"), bool(git("status", "--porcelain", "--untracked-files=no"))


def commit_label() -> str:
    """The short commit of the working tree, marked when tracked files have uncommitted changes."""
    commit, dirty = commit_state()
    return commit + (" (with uncommitted changes)" if dirty else "")


def write_provenance(cfg: ExperimentConfig, root: Path) -> None:
    """What made this folder's tables: the command, the commit, the config and the machine."""
    import os
    import platform

    commit, dirty = commit_state()
    (root / "provenance.json").write_text(json.dumps(dict(
        command="python -m experiments.run " + " ".join(sys.argv[1:]), commit=commit, dirty=dirty,
        config=f"experiments/configs.py::CONFIGS[{cfg.system!r}]", config_fingerprint=fingerprint(cfg),
        machine=f"{platform.machine()}, {os.cpu_count()} CPU cores, JAX {jax.__version__} on "
                f"{jax.default_backend()} ({jax.device_count()} device(s))", packages=package_versions()), indent=1))


# the installed packages whose versions can change a result's last bits (pyproject.toml pins only minimums)
RESULT_PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx", "orbax-checkpoint")


def package_versions() -> str:
    """``name version`` of each of ``RESULT_PACKAGES`` that is installed, comma-separated."""
    from importlib import metadata

    found = []
    for name in RESULT_PACKAGES:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            pass
    return ", ".join(found)


def write_robot_reports(cfg: ExperimentConfig, root: Path, system, results: dict, params, title: str) -> None:
    main = {k: v for k, v in results.items() if k != "OCCAM + refine"}
    md = report.write_table(report.robot_rows(main, cfg.last_k), root / "table", title)
    if "OCCAM" in results and "OCCAM + refine" in results:
        report.write_table(report.robot_rows({k: results[k] for k in ("OCCAM", "OCCAM + refine")}, cfg.last_k),
                           root / "search", f"{system.name}: random search vs + gradient refinement (equal budget)")
    if hasattr(system, "gain_class"):
        report.write_table(report.gain_class_rows(main, system.gain_class_names, system.gain_class), root / "gain_classes",
                           f"{system.name}: share of trials run with each {system.gain_class_kind} "
                           "(launched runs, trials up to a crash)")
    pooled = {k: report.pool(v) for k, v in main.items()}
    report.plot_reward_curve(pooled, root / "reward_curve.png", cfg.x_per_trial, cfg.x_label,
                             f"{system.name}: reward minus Nominal ({cfg.test_set})")
    report.plot_raw_metrics(pooled, system.metric_names, root / "raw_metrics.png", cfg.x_per_trial, cfg.x_label,
                            f"{system.name}: raw metrics of runs not crashed")
    name = system.params.names[cfg.embed_param]
    if "OCCAM" in results:
        report.plot_weight_embedding(results["OCCAM"][0], params, cfg.embed_param, name, root / "weight_embedding.png",
                                     f"{system.name}: adapted basis weights (PCA), coloured by {name}")
    print(md)


def write_reports(cfg: ExperimentConfig, root: Path, system, results: dict, title: str) -> None:
    main = {m: results[m] for m in ("Reptile", "F-PACOH", "LK-GP", "OCCAM (no-meta)", "OCCAM (context-only)", "OCCAM")
            if m in results}
    md = report.write_table(report.benchmark_rows(system.name, main, cfg.last_k), root / "table",
                            f"{title} (supp. Table 10 rows)")
    pair = ("OCCAM", "OCCAM + refine")
    search_rows = report.benchmark_rows(system.name, {m: results[m] for m in pair}, cfg.last_k) if all(
        m in results for m in pair) else []
    if search_rows:
        report.write_table(search_rows, root / "search", f"{system.name}: random search vs + gradient refinement "
                                                          "(equal model-evaluation budget)")
    variant = cfg.loss_variant_row()
    if variant in results:
        report.write_table(report.benchmark_rows(system.name, {m: results[m] for m in ("OCCAM", variant)},
                                                 cfg.last_k), root / "loss_comparison",
                           f"{system.name}: phase-2 loss, OCCAM ({cfg.occam_loss.upper()}, its loss here) vs "
                           f"{variant} (MSE: filter-then-predict, the paper's; NLL: ALPaCA)")
    report.write_table(report.benchmark_curve_rows(system.name, main), root / "curves",
                       f"{system.name}: value per trial beside the paper's curves (supp. Fig. 1)")
    pooled = {k: report.pool(v) for k, v in results.items()}
    report.plot_best_so_far(system.name, pooled, root / "best_per_trial.png")
    report.plot_benchmark_curves(system.name, {k: pooled[k] for k in main}, root / "value_per_trial.png")
    print(md)


def stage_normaliser(cfg: ExperimentConfig) -> None:
    """Regenerate the system's fixed reporting normaliser in sims/normalisers.json."""
    from occam_jax.normaliser import RECIPE, reference_statistics
    from sims import NORMALISERS, reporting_normalisers

    system = dataclasses.replace(system_of(cfg), normaliser=None)
    stats = reference_statistics(system)
    table = dict(reporting_normalisers())
    table[cfg.system] = dict(metrics=list(system.metric_names), mean=list(stats.mean), std=list(stats.std),
                             recipe=RECIPE)
    NORMALISERS.write_text(json.dumps(table, indent=1) + "\n")
    print(f"[normaliser] {cfg.system}: mean {stats.mean}, std {stats.std} -> {NORMALISERS}")


# ---------------------------------------------------------------------------------------
STAGES = {
    "dataset": "generate (or resume) the meta-training dataset",
    "train": "meta-train OCCAM for every training seed in one program (resumable)",
    "train-nll": "meta-train the ALPaCA-NLL phase-2 variant",
    "train-baselines": "meta-train Reptile (and F-PACOH on gain-only systems) for every training seed",
    "eval": "evaluate every method on the config's test set; tables and figures",
    "eval-ood": "evaluate every method of a robot on its out-of-distribution set -> <folder>/ood/",
    "all": "dataset, train and eval",
    "paper": "the paper's comparison under --protocol paper: dataset, train, train-nll (where a row runs the "
             "NLL model), train-baselines, eval and (robots) eval-ood, with the paper's rows (configs.PAPER_ROWS)",
    "normaliser": "regenerate the system's fixed reporting normaliser (sims/normalisers.json)",
}


# stages that split their work over the processes of a jax.distributed run (process 0 writes)
MULTI_PROCESS_STAGES = ("dataset", "train", "train-nll", "eval", "eval-ood", "all")


def system_option(text: str) -> tuple:
    """``NAME=VALUE`` as (name, value), the value read as an int, a float or else a string."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    for kind in (int, float):
        try:
            return name, kind(value)
        except ValueError:
            pass
    return name, value


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="stage", required=True, metavar="STAGE")
    for stage, help_ in STAGES.items():
        p = sub.add_parser(stage, help=help_, description=help_)
        p.add_argument("--system", default="branin", choices=sorted(SYSTEMS), metavar="SYSTEM",
                       help=f"one of {', '.join(sorted(SYSTEMS))} (default branin)")
        p.add_argument("--results", default="results", help="results root folder (default: results)")
        p.add_argument("--smoke", action="store_true", help="tiny sizes, for a quick check")
        p.add_argument("--no-progress", action="store_true")
        p.add_argument("--fresh", action="store_true", help="delete this system's results folder first")
        p.add_argument("--n-tasks", type=int, default=None,
                       help="dataset size in tasks instead of the config's; results go to <results>/<system>_<N>tasks/")
        p.add_argument("--seeds", type=int, default=None, help="number of training seeds (default: the config's)")
        p.add_argument("--protocol", default="default", choices=PROTOCOLS,
                       help="'paper': the paper's trial counts, search candidates, test sets and seed counts "
                            "(results go to <results>/<system>_paper/)")
        p.add_argument("--system-option", action="append", default=[], metavar="NAME=VALUE", type=system_option,
                       help="set a system option over the config's (repeatable), e.g. braking=curvature")
        distributed.add_arguments(p)
        if stage in ("eval", "eval-ood", "all", "paper"):
            p.add_argument("--only", default=None, help="comma-separated method names to evaluate (default: all)")
            p.add_argument("--test-set", default=None, help="evaluation set by name (default: the config's, 'ood')")
    from experiments import sweep

    sweep.add_parser(sub)
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.stage == "sweep":
        from experiments import sweep

        return sweep.run(args)
    try:
        if args.stage == "paper":
            args.protocol = "paper"
        cfg = get_config(args.system, smoke=args.smoke, protocol=args.protocol)
        if args.n_tasks is not None:
            if args.n_tasks < 20:
                raise ValueError(f"--n-tasks must be >= 20 (training holds out 5% of the tasks), got {args.n_tasks}")
            cfg = cfg.scaled(n_tasks=args.n_tasks)
        if args.seeds is not None:
            if args.seeds < 1:
                raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
            cfg = cfg.scaled(train_seeds=tuple(range(args.seeds)))
        protocol_test_set = cfg.test_set
        if getattr(args, "test_set", None):
            cfg = cfg.scaled(test_set=args.test_set)
        if args.system_option:
            cfg = with_system_options(cfg, args.system_option)
            try:
                system_of(cfg)  # unknown or invalid options fail here, before any work
            except TypeError as err:
                raise ValueError(f"--system-option: {err}") from err
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.stage == "normaliser":
        stage_normaliser(cfg)
        return 0
    try:
        multi = distributed.initialize_from_args(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if multi and args.stage not in MULTI_PROCESS_STAGES:
        print(f"error: `{args.stage}` runs in one process; {', '.join(MULTI_PROCESS_STAGES)} shard over several",
              file=sys.stderr)
        return 2
    folder = args.system if args.n_tasks is None else f"{args.system}_{args.n_tasks}tasks"
    root = Path(args.results) / (folder if args.protocol == "default" else f"{folder}_{args.protocol}")
    try:
        lock = hold_folder(root) if distributed.is_main() else None
    except RuntimeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        return run_stages(args, cfg, root, protocol_test_set)
    finally:
        if lock is not None:
            lock.close()


def run_stages(args, cfg: ExperimentConfig, root: Path, protocol_test_set: str) -> int:
    """The stages of ``args.stage`` under ``root`` (the folder ``main`` holds); returns the exit code."""
    if args.fresh and root.exists() and distributed.is_main():
        shutil.rmtree(root)
    distributed.barrier("experiments.run.fresh")
    root.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    only = args.only.split(",") if getattr(args, "only", None) else None
    if args.stage == "paper":
        stages, only = paper_plan(cfg, root, only)
    else:
        stages = {"all": ["dataset", "train", "eval"]}.get(args.stage, [args.stage])
    if args.stage == "paper" and distributed.is_main():
        print(paper_estimate(args.system))
    elapsed, run_index = {}, None
    try:
        for stage in stages:
            t0 = time.time()
            if stage == "dataset":
                stage_dataset(cfg, root, progress)
            elif stage == "train":
                stage_train(cfg, root, progress)
            elif stage == "train-nll":
                stage_train(cfg, root, progress, phase2_loss="nll")
            elif stage == "train-baselines":
                baselines.stage_train_baselines(cfg, root, system_of(cfg), model_dir)
            elif stage == "eval-ood":
                if cfg.test_set == "ood":
                    raise ValueError(f"{args.system}'s test set under this protocol is already 'ood': run `eval`")
                stage_eval(cfg.scaled(test_set="ood"), root, progress, only=only, out=root / "ood")
            else:
                stage_eval(cfg, root, progress, only=only,
                           out=None if cfg.test_set == protocol_test_set else root / cfg.test_set,
                           with_extras=True if args.stage == "paper" else None)
            elapsed[stage] = round(time.time() - t0, 1)
            if len(stages) > 1:
                print(f"[{stage}] stage done in {elapsed[stage]:.0f} s")
                if distributed.is_main():  # after every stage: an interrupted run keeps its finished stages' times
                    run_index = record_timings(root, args.stage, elapsed, run_index)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        print(f"hint: results folder {root}; `python -m experiments.run all --system {args.system} --results "
              f"{args.results}` makes every stage, `--fresh` starts it anew", file=sys.stderr)
        return 2
    return 0


def hold_folder(root: Path):
    """An exclusive lock on the results folder ``root`` for this process's lifetime (``fcntl.flock`` on
    ``.<name>.lock`` beside it, so ``--fresh`` cannot delete it; released when the returned file is closed
    or the process ends).  A second run on the same folder would overwrite the first's checkpoints
    mid-save: it raises RuntimeError naming the folder and the process that holds it."""
    root.parent.mkdir(parents=True, exist_ok=True)
    f = open(root.parent / f".{root.name}.lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise RuntimeError(f"{root} is in use by another run ({holder}); wait for it to finish or pass "
                           "another --results folder") from None
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()}")
    f.flush()
    return f


def paper_plan(cfg: ExperimentConfig, root: Path, only: list[str] | None = None) -> tuple[list[str], list[str] | None]:
    """(stages, rows) of ``paper`` for ``cfg`` (under the paper protocol): the system's ``PAPER_ROWS`` that it
    can have unless ``only`` names rows; ``train-nll`` only where OCCAM or an evaluated row runs the NLL model."""
    if only is None:
        builders = method_builders(cfg, root, system_of(cfg))
        only = [row for row in PAPER_ROWS.get(cfg.system, ()) if row in builders] or None
    nll = cfg.occam_loss == "nll" or only is None or cfg.loss_variant_row() in only
    robot = cfg.system not in PAPER_TRIALS
    return ["dataset", "train"] + ["train-nll"] * nll + ["train-baselines", "eval"] + ["eval-ood"] * robot, only


def record_timings(root: Path, command: str, elapsed: dict, run_index: int | None = None) -> int:
    """Write this run's seconds per stage so far to ``root/timings.json``: a new entry when
    ``run_index`` is None, else entry ``run_index`` replaced (a resumed run's stages that found their
    outputs take seconds; every run is kept, in order). Returns the entry's index."""
    path = root / "timings.json"
    try:
        runs = json.loads(path.read_text()) if path.exists() else []
    except json.JSONDecodeError:  # a damaged record: keep this run's times rather than fail after the work
        runs = []
    entry = dict(command=command, commit=commit_label(), stages=dict(elapsed), total_s=round(sum(elapsed.values()), 1))
    if run_index is None or run_index >= len(runs):
        runs.append(entry)
        run_index = len(runs) - 1
    else:
        runs[run_index] = entry
    path.write_text(json.dumps(runs, indent=1))
    return run_index


def paper_estimate(system: str) -> str:
    """One line: the minutes each stage of ``paper`` took for ``system`` on the project's 2-core CPU."""
    minutes = PAPER_MINUTES.get(system)
    if not minutes:
        return f"[paper] {system}: no measured stage times to estimate from"
    parts = ", ".join(f"{k} {v:g}" for k, v in minutes.items())
    return (f"[paper] {system}: about {sum(minutes.values()):.0f} min on the 2-core CPU ({parts} min)")


if __name__ == "__main__":
    raise SystemExit(main())
