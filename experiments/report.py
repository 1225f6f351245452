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


def benchmark_rows(system: str, results: dict, last_k: int) -> list[dict]:
    """Table-10 rows: raw f averaged over the last ``last_k`` trials, mean ± std over runs x seeds."""
    scale = BENCH_SCALE.get(system, 1.0)
    paper = PAPER_TABLE10.get(system, {})
    unit = " (x 1e-4)" if scale != 1.0 else ""
    rows = []
    for name, ep in results.items():
        final = ep.metrics[..., -last_k:, 0].mean(-1) * scale  # (R, S)
        rows.append({
            "method": name,
            f"ours: last-{last_k} value{unit}": f"{final.mean():.3g} ± {final.std():.3g}",
            f"paper{unit}": paper.get(name, "-"),
            "best found (mean)": f"{(ep.metrics[..., 0].min(-1) * scale).mean():.3g}",
            "runs": int(final.size),
        })
    return rows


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
