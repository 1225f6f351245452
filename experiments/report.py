"""Tables (markdown + CSV) and figures (PNG) from evaluation results."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

# supp. Table 10 (benchmarks: average value over the last 5 trials; Hartmann x 1e-4)
PAPER_TABLE10 = {
    "branin": {"OCCAM": "1.65 ± 0.49", "OCCAM (no-meta)": "1.80 ± 0.77", "OCCAM (context-only)": "4.25 ± 3.92",
               "F-PACOH": "2.26 ± 0.70", "Reptile": "3.47 ± 11.79"},
    "hartmann": {"OCCAM": "3.14 ± 5.97", "OCCAM (no-meta)": "7.42 ± 11.4", "OCCAM (context-only)": "12.83 ± 15.7",
                 "F-PACOH": "3.30 ± 4.55", "Reptile": "1.14 ± 1.98"},
}
BENCH_SCALE = {"branin": 1.0, "hartmann": 1e4}

# supp. Fig. 1: the paper's per-trial curves (raw value, mean over test vectors and seeds), read off the
# figure: method -> [(first trial, last trial, low, high)], in the units of Table 10 (Hartmann x 1e-4).
# A single value has low == high; a range is the band the curve stays in over those trials.
_BRANIN_WINDOWS = ((0, 0), (15, 19), (40, 40), (60, 60), (95, 99))
_BRANIN_OCCAM = [(a, b, v, v) for (a, b), v in zip(_BRANIN_WINDOWS, (4.3, 3.2, 2.3, 1.9, 1.65))]
PAPER_FIG1 = {
    "branin": {
        "OCCAM": _BRANIN_OCCAM,
        "OCCAM (no-meta)": _BRANIN_OCCAM,  # the paper's no-meta curve lies within about 0.1 of OCCAM's
        "OCCAM (context-only)": [(a, b, 4.25, 4.25) for a, b in _BRANIN_WINDOWS],  # flat
        "F-PACOH": [(0, 0, 5.4, 5.4), (30, 30, 2.7, 2.7), (99, 99, 2.2, 2.2)],
        "Reptile": [(0, 0, 10.6, 10.6), (30, 30, 4.0, 4.0), (99, 99, 3.4, 3.4)],
    },
    "hartmann": {
        "OCCAM": [(0, 0, 14.0, 14.0), (10, 10, 6.0, 6.0), (20, 30, 3.0, 3.0), (39, 39, 2.0, 2.0)],
        "OCCAM (no-meta)": [(15, 39, 7.0, 7.0)],
        "OCCAM (context-only)": [(0, 39, 13.0, 18.0)],
        "F-PACOH": [(0, 39, 3.0, 5.0)],
        "Reptile": [(0, 39, 1.0, 2.0)],
    },
}


def write_table(rows: list[dict], path_stem: Path, title: str = "") -> str:
    """Write ``rows`` (same keys) as ``<stem>.md`` and ``<stem>.csv``; returns the markdown."""
    path_stem = Path(path_stem)
    path_stem.parent.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0])
    with open(path_stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)
    lines = ([f"### {title}", ""] if title else []) + [
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
    ] + ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    md = "\n".join(lines) + "\n"
    path_stem.with_suffix(".md").write_text(md)
    return md


def pool(eps) -> "Episode":
    """Episodes of several training seeds (each (R, S, ...)) as one, runs concatenated: (K*R, S, ...)."""
    eps = eps if isinstance(eps, list) else [eps]
    return type(eps[0])(*(np.concatenate(xs) for xs in zip(*eps)))


def spread(values_per_seed: list[np.ndarray]) -> str:
    """Between-training-seed spread: mean ± std of the per-seed means ('-' for one seed)."""
    means = np.asarray([np.mean(v) for v in values_per_seed])
    return f"{means.mean():.3g} ± {means.std():.3g}" if len(means) > 1 else "-"


def per_vector_spread(values_per_seed: list[np.ndarray]) -> float:
    """The paper's spread convention: for each test vector, the variance across all its runs (run
    seeds x training seeds), averaged over the test vectors; its square root.  Each item (R, S)."""
    v = np.concatenate([np.asarray(x) for x in values_per_seed], axis=1)  # (R, K*S)
    return float(np.sqrt(np.mean(np.var(v, axis=1))))


def benchmark_rows(system: str, results: dict, last_k: int) -> list[dict]:
    """Table-10 rows: raw f averaged over the last ``last_k`` trials; mean ± std over all runs x seeds x
    training seeds, and the spread between training seeds.  ``results``: name -> list of Episodes."""
    scale = BENCH_SCALE.get(system, 1.0)
    paper = PAPER_TABLE10.get(system, {})
    unit = " (x 1e-4)" if scale != 1.0 else ""
    rows = []
    for name, eps in results.items():
        eps = eps if isinstance(eps, list) else [eps]
        finals = [ep.metrics[..., -last_k:, 0].mean(-1) * scale for ep in eps]  # each (R, S)
        final = np.concatenate([f.reshape(-1) for f in finals])
        best = np.concatenate([(ep.metrics[..., 0].min(-1) * scale).reshape(-1) for ep in eps])
        rows.append({
            "method": name,
            f"ours: last-{last_k} value{unit}": f"{final.mean():.3g} ± {final.std():.3g}",
            "between training seeds": spread(finals),
            "per-vector std (paper's ±)": f"{per_vector_spread(finals):.3g}",
            f"paper{unit}": paper.get(name, "-"),
            "best found (mean)": f"{best.mean():.3g}",
            "runs": int(final.size),
            "training seeds": len(eps),
        })
    return rows


def _window(first: int, last: int) -> str:
    return str(first) if first == last else f"{first}-{last}"


def benchmark_curve_rows(system: str, results: dict) -> list[dict]:
    """supp. Fig. 1 in numbers: each method's raw value per trial (mean over runs and training seeds),
    averaged over the trial windows that the paper's curve was read at, beside the read-off value.
    Methods without a read-off get the windows of OCCAM's."""
    scale = BENCH_SCALE.get(system, 1.0)
    paper = PAPER_FIG1.get(system, {})
    unit = " (x 1e-4)" if scale != 1.0 else ""
    rows = []
    for name, eps in results.items():
        eps = eps if isinstance(eps, list) else [eps]
        T = eps[0].metrics.shape[-2]
        windows = paper.get(name) or [(a, b, None, None) for a, b, *_ in paper.get("OCCAM", [(0, T - 1)])]
        for first, last, low, high in windows:
            if last >= T:
                continue
            per_seed = [ep.metrics[..., first:last + 1, 0].mean(-1) * scale for ep in eps]  # each (R, S)
            pooled = np.concatenate([v.reshape(-1) for v in per_seed])
            read = "-" if low is None else (f"{low:.3g}" if low == high else f"{low:.3g}-{high:.3g}")
            rows.append({"method": name, "trials": _window(first, last),
                         f"ours: value{unit}": f"{pooled.mean():.3g}", "between training seeds": spread(per_seed),
                         f"paper (read off supp. Fig. 1){unit}": read})
    return rows


def plot_benchmark_curves(system: str, results: dict, path: Path) -> None:
    """supp. Fig. 1: raw value per trial, mean over runs and training seeds, with the paper's curves'
    read-off values as markers (a band where the paper's curve stays in a range) in the same colour."""
    plt = _plt()
    scale = BENCH_SCALE.get(system, 1.0)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, ep in results.items():
        f = ep.metrics[..., 0].reshape(-1, ep.metrics.shape[-2]) * scale
        (line,) = ax.plot(np.arange(f.shape[-1]), f.mean(0), label=name)
        for first, last, low, high in PAPER_FIG1.get(system, {}).get(name, []):
            if first == last:
                ax.plot([first], [low], "o", mfc="none", color=line.get_color())
            else:
                ax.fill_between([first, last], [low] * 2, [high] * 2, color=line.get_color(), alpha=0.15, lw=0)
                ax.plot([first, last], [(low + high) / 2] * 2, "--", color=line.get_color(), lw=1)
    ax.set_xlabel("trial")
    ax.set_ylabel("value per trial" + (" (x 1e-4)" if scale != 1.0 else "") + " (lower is better)")
    ax.set_title(f"{system}: value per trial (markers: the paper's, supp. Fig. 1)")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_best_so_far(system: str, results: dict, path: Path) -> None:
    """supp. Fig. 1: best value found so far per trial, mean over runs and seeds (± sem band)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, ep in results.items():
        best = np.minimum.accumulate(ep.metrics[..., 0], axis=-1).reshape(-1, ep.metrics.shape[-2])
        m, s = best.mean(0), best.std(0) / np.sqrt(best.shape[0])
        t = np.arange(1, len(m) + 1)
        ax.plot(t, m, label=name)
        ax.fill_between(t, m - s, m + s, alpha=0.2)
    ax.set_xlabel("trial")
    ax.set_ylabel("best value found (lower is better)")
    ax.set_title(f"{system}: minima found per trial")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_training(log: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in log]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(ep, [r["train_loss"] for r in log], label="train loss (phase loss)")
    ax.plot(ep, [r["filter_mse"] for r in log], label="val: filter-then-predict MSE")
    ax.plot(ep, [r["filter_unseen_mse"] for r in log], label="val: unseen-point MSE")
    ax.plot(ep, [r["phase1_mse"] for r in log], label="val: shared-weights MSE")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------
# Robots
def trial_rewards(ep):
    """Per-trial reward with the paper's convention: 0 once a run has crashed. (R, S, T)."""
    return np.where(ep.alive & ~ep.crashed, ep.reward, 0.0)


def robot_rows(results: dict, last_k: int) -> list[dict]:
    """Final reward (mean of the last ``last_k`` trials, crash = 0) and crash %, over launched runs;
    mean ± std over all runs, and the spread between training seeds.  ``results``: name -> list of Episodes."""
    rows = []
    for name, eps in results.items():
        eps = eps if isinstance(eps, list) else [eps]
        per_seed = [_robot_finals(ep, last_k) for ep in eps]
        final = np.concatenate([f for f, _, _ in per_seed])
        crashed = np.concatenate([c for _, c, _ in per_seed])
        survivors = np.concatenate([s for _, _, s in per_seed])
        rows.append({
            "method": name,
            f"final reward (last {last_k}, crash = 0)": f"{final.mean():.3f} ± {final.std():.3f}",
            "between training seeds": spread([f for f, _, _ in per_seed]),
            "final reward (runs without crash)": f"{survivors.mean():.3f} ± {survivors.std():.3f}"
            if survivors.size else "-",
            "crash %": f"{100 * crashed.mean():.1f}",
            "crash % between seeds": spread([100 * c for _, c, _ in per_seed]),
            "launched runs": int(crashed.size),
            "launch failures": int(sum((~ep.launched).sum() for ep in eps)),
        })
    return rows


def gain_class_rows(results: dict, names: tuple[str, ...], classify) -> list[dict]:
    """Share of each method's trials run with each class of gains (e.g. the quadruped's gait):
    trials of launched runs up to and including a crash.  ``classify``: gains (..., G) -> (...,) int."""
    rows = []
    for method, eps in results.items():
        ep = pool(eps)
        launched = ep.launched.reshape(-1)
        ran = ep.alive.reshape(launched.size, -1)[launched]
        cls = classify(ep.gains).reshape(launched.size, -1)[launched][ran]
        counts = np.bincount(cls, minlength=len(names))
        rows.append({"method": method, "trials": int(ran.sum()),
                     **{n: f"{c / max(ran.sum(), 1):.1%}" for n, c in zip(names, counts)}})
    return rows


def _robot_finals(ep, last_k: int):
    """(final rewards, crashed flags, survivors' final rewards) over the launched runs of one Episode."""
    launched = ep.launched.reshape(-1)
    r = trial_rewards(ep).reshape(launched.size, -1)[launched]
    crashed = ep.crashed.reshape(launched.size, -1)[launched].any(-1)
    survivors = ep.reward.reshape(launched.size, -1)[launched][~crashed][:, -last_k:].mean(-1)
    return r[:, -last_k:].mean(-1), crashed, survivors


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_reward_curve(results: dict, path: Path, x_per_trial: float, x_label: str, title: str,
                      baseline: str = "Nominal") -> None:
    """Main-paper figure: per-trial reward minus the baseline's, over launched runs."""
    plt = _plt()
    base = trial_rewards(results[baseline])[results[baseline].launched].mean(0) if baseline in results else 0.0
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, ep in results.items():
        r = trial_rewards(ep)[ep.launched]
        x = x_per_trial * np.arange(1, r.shape[-1] + 1)
        ax.plot(x, r.mean(0) - base, label=name)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel(x_label)
    ax.set_ylabel(f"reward - {baseline}")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_raw_metrics(results: dict, metric_names, path: Path, x_per_trial: float, x_label: str, title: str):
    """supp. Figs. 2-4: raw metrics per trial, averaged over runs still flying (not crashed)."""
    plt = _plt()
    M = len(metric_names)
    fig, axes = plt.subplots(1, M, figsize=(3.2 * M, 3.2))
    for name, ep in results.items():
        ok = ep.alive & ~ep.crashed & ep.launched[..., None]
        for j, ax in enumerate(np.atleast_1d(axes)):
            m = np.where(ok, ep.metrics[..., j], np.nan).reshape(-1, ok.shape[-1])
            x = x_per_trial * np.arange(1, m.shape[-1] + 1)
            with np.errstate(all="ignore"):
                ax.plot(x, np.nanmean(m, 0), label=name)
            ax.set_title(metric_names[j], fontsize=9)
            ax.set_xlabel(x_label, fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def pca_2d(x: np.ndarray) -> np.ndarray:
    """Project rows of x (N, B) onto their first two principal components (N, 2)."""
    x = x - x.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    return x @ vt[:2].T


def plot_weight_embedding(ep, params: np.ndarray, param_index: int, param_name: str, path: Path, title: str):
    """supp. Fig. 6: adapted basis weights (final belief mean) in 2-D, coloured by one parameter.

    PCA instead of t-SNE: deterministic and needs no extra dependency; both are label-free."""
    plt = _plt()
    R, S = ep.launched.shape
    w = ep.weights[:, :, -1, :].reshape(R * S, -1)
    colour = np.repeat(params[:, param_index], S)
    keep = ep.launched.reshape(-1)
    z = pca_2d(w[keep])
    fig, ax = plt.subplots(figsize=(5, 4))
    sc = ax.scatter(z[:, 0], z[:, 1], c=colour[keep], cmap="viridis", s=12)
    fig.colorbar(sc, label=param_name)
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
