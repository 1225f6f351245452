"""``make report``: gather the tables under ``results/`` into ``docs/results.md``.

Each system's section names the command, the commit and the config that made its tables
(``results/<system>/provenance.json``, written by the eval stage) and the machine it ran on.
Each ``results/bench*.json`` (``make bench``; e.g. ``bench.json`` from a CPU, another name from a
GPU machine) adds a section with its targets, the device and the commit; ``results/notes.md``, when
present, is placed after the introduction (commentary on the tables, such as the reasons for misses).
With ``--keep``, the sections of folders (and benchmark files) that ``results/`` no longer holds are
carried over verbatim from the existing document, each still naming the command and commit that made it,
and so is its commentary when ``results/notes.md`` is absent: rerunning one system updates its sections
without discarding the others'.

    python -m experiments.results_doc [--results results] [--out docs/results.md] [--keep]
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

READING = """How to read the tables. Benchmark rows give the raw function value averaged over the last
trials (lower is better; Hartmann in units of 1e-4) as mean ± std over every run (test vectors x
run seeds x training seeds); *between training seeds* is the mean ± std of the per-training-seed
means, the part of the spread that a new training run would change; *per-vector std* is the
paper's convention (for each test vector the std over all its runs, root-mean-squared over the
vectors).  Robot rows give the reported reward (fixed per-system normaliser, a crashed run scores
0 from its crash on) and the crash rate.  Folders named `<system>_paper` were made with
`--protocol paper` (100 trials on Branin, 40 on Hartmann, uniform candidates; on Hartmann the OCCAM
rows run the NLL phase-2 loss, which validation chose over the paper's MSE, and the MSE model is the
row beside them; in-distribution test sets on the robots; the race car under the original code's
braking and crash rules)."""

TABLES = ("table", "curves", "gain_classes", "search", "loss_comparison", "mass_drop", "friction_sweep",
          "drifting_grip", "sensitivity", "sensitivity_model_nll", "sensitivity_model_cal", "sensitivity_f_pacoh")


# supp. Table 11 (in-distribution robots): (average final reward, crash %) per method and robot
PAPER_TABLE11 = {
    "Nominal": {"racecar": ("0.50 ± 0", 0), "quadrotor": ("1.15 ± 0.13", 47.9), "quadruped": ("0.66 ± 0.9", 14.7)},
    "LK-GP": {"racecar": ("0.49 ± 0.08", 0), "quadrotor": ("1.79 ± 0.38", 37.7), "quadruped": ("0.74 ± 0.08", 8.3)},
    "Reptile": {"racecar": ("0.42 ± 0.13", 2.7), "quadrotor": ("1.19 ± 0.37", 33.8), "quadruped": ("0.72 ± 0.1", 9.4)},
    "L1-adaptive": {"quadrotor": ("1.37 ± 0.55", 57.5)},
    "OCCAM (context-only)": {"racecar": ("0.47 ± 0.06", 2), "quadrotor": ("1.94 ± 0.26", 32.5),
                             "quadruped": ("0.76 ± 0.07", 5.6)},
    "OCCAM": {"racecar": ("0.44 ± 0.19", 4), "quadrotor": ("1.82 ± 0.40", 37.5), "quadruped": ("0.74 ± 0.09", 8.7)},
}
ROBOTS = ("racecar", "quadrotor", "quadruped")
TABLE11_TITLE = "Table 11 (in-distribution robots) beside the paper"


def markdown_rows(text: str) -> list[dict]:
    """The rows of the first markdown table in ``text`` as dicts keyed by its header cells."""
    lines = [line.strip() for line in text.splitlines()]
    start = next((i for i, line in enumerate(lines) if line.startswith("|")), None)
    if start is None:
        return []
    cells = lambda line: [c.strip() for c in line.strip("|").split("|")]
    head, rows = cells(lines[start]), []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(dict(zip(head, cells(line))))
    return rows


def table11_section(root: Path, kept: dict | None = None) -> str:
    """supp. Table 11 beside ours: for each robot with a ``<robot>_paper/table.csv`` (or, failing that, a
    kept ``<robot>_paper`` section of ``kept``: name -> text), each of the paper's rows (ours: final
    reward mean ± std over runs, its spread between training seeds, crash %), then the other rows of our
    table (the paper search without the safe mode, the NLL loss, no-meta)."""
    tables = {}
    for robot in ROBOTS:
        path = root / f"{robot}_paper" / "table.csv"
        if path.exists():
            with open(path, newline="") as f:
                tables[robot] = {r["method"]: r for r in csv.DictReader(f)}
        elif kept and f"{robot}_paper" in kept:
            tables[robot] = {r["method"]: r for r in markdown_rows(kept[f"{robot}_paper"])}
    if not tables:
        return ""
    reward, crash = "final reward (last 5, crash = 0)", "crash %"
    head = "| method | " + " | ".join(f"{r}: ours (between training seeds) | {r}: crash % | {r}: paper, crash %"
                                      for r in tables) + " |"
    lines = [f"## {TABLE11_TITLE}", "",
             "Assembled by `make report` from the `<robot>_paper/table.csv` files below (each section names its "
             "command and commit). Our rewards use each system's fixed normaliser and the paper's its own "
             "scalers, so rewards compare only within a column; crash rates compare directly.", "",
             head, "|---|" + "---|" * (3 * len(tables))]
    ours_only = [m for t in tables.values() for m in t if m not in PAPER_TABLE11]
    for method in list(PAPER_TABLE11) + list(dict.fromkeys(ours_only)):
        cells = []
        for robot, table in tables.items():
            row, paper = table.get(method), PAPER_TABLE11.get(method, {}).get(robot)
            cells += [f"{row[reward]} ({row['between training seeds']})" if row else "-", row[crash] if row else "-",
                      f"{paper[0]}, {paper[1]:g} %" if paper else "-"]
        if any(c != "-" for c in cells):
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def section(folder: Path, name: str | None = None) -> str:
    """The tables of one results folder under the heading ``name`` (default the folder's name)."""
    prov = json.loads((folder / "provenance.json").read_text()) if (folder / "provenance.json").exists() else {}
    lines = [f"## {name or folder.name}", ""]
    if prov:
        dirty = " (with uncommitted changes)" if prov.get("dirty") else ""
        lines += [f"Made by `{prov['command']}` at commit `{prov['commit']}`{dirty}, config `{prov['config']}` "
                  f"(fingerprint `{prov['config_fingerprint']}`), on {prov['machine']}"
                  + (f"; {prov['packages']}" if prov.get("packages") else "") + ".", ""]
    for name in TABLES:
        md = folder / f"{name}.md"
        if md.exists():
            lines += [md.read_text().strip(), ""]
    if (folder / "timings.json").exists():
        lines += [timings_table(json.loads((folder / "timings.json").read_text())), ""]
    return "\n".join(lines)


def timings_table(runs: list) -> str:
    """Minutes per stage of every recorded run of a multi-stage command (``timings.json``)."""
    stages = list(dict.fromkeys(k for r in runs for k in r["stages"]))
    lines = ["### Time per stage (minutes; a resumed run skips finished work)", "",
             "| run | command | commit | " + " | ".join(stages) + " | total |",
             "|---|---|---|" + "---|" * (len(stages) + 1)]
    for i, r in enumerate(runs, 1):
        cells = [f"{r['stages'][k] / 60:.1f}" if k in r["stages"] else "-" for k in stages]
        lines.append(f"| {i} | {r['command']} | `{r['commit']}` | " + " | ".join(cells) + f" | {r['total_s'] / 60:.1f} |")
    return "\n".join(lines)


def bench_section(path: Path) -> str:
    """The targets of one ``make bench`` JSON file as a table, with the machine, devices and commit."""
    bench = json.loads(path.read_text())
    info, res, targets = bench["info"], bench["results"], bench.get("targets", {})
    lines = [f"## Benchmarks: {path.name}", "",
             f"Made by `python -m experiments.bench` (`make bench`) at commit `{info.get('commit', '?')}` on "
             f"{info['machine']}, backend {info['backend']} ({info['device_kind']} x {info['device_count']}), JAX "
             f"{info['jax']}. Lower is better for every measure; the times exclude compilation (`make bench` also "
             f"writes the compile times and every other figure to its JSON file).", "",
             "| measure | value | target | met |", "|---|---|---|---|"]
    for name, target in targets.items():
        if name in res:
            value = res[name]
            lines.append(f"| `{name}` | {value:.4g} | {target:g} | {'yes' if value < target else '**no**'} |")
    failed = bench.get("errors", {})
    if failed:
        lines += ["", "Entries that failed: " + "; ".join(f"`{k}` ({v})" for k, v in failed.items()) + "."]
    return "\n".join(lines) + "\n"


def split_sections(doc: str) -> tuple[str, dict[str, str]]:
    """(the commentary between the reading guide and the first section, {section name: its text}) of a
    document this module wrote; Table 11's assembled section is left out (it is rebuilt)."""
    parts = doc.split("\n## ")
    intro, sections = parts[0], {}
    for part in parts[1:]:
        sections[part.partition("\n")[0].strip()] = "## " + part.rstrip() + "\n"
    sections.pop(TABLE11_TITLE, None)
    commentary = intro.split(READING, 1)[1].strip() if READING in intro else ""
    return commentary, sections


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.results_doc", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", default="results")
    ap.add_argument("--out", default="docs/results.md")
    ap.add_argument("--note", default="", help="a line on the run conditions (e.g. other jobs sharing the machine)")
    ap.add_argument("--keep", action="store_true",
                    help="carry over from the existing --out document the sections of folders that --results lacks")
    args = ap.parse_args(argv)
    root, out = Path(args.results), Path(args.out)
    # each system's folder, then the folders of its other test sets (<folder>/<test set>/, e.g. a paper
    # folder's out-of-distribution evaluation)
    systems = [p for p in root.glob("*") if (p / "table.md").exists()]
    folders = sorted(systems + [q for p in systems for q in p.glob("*") if (q / "table.md").exists()])
    commentary, kept = "", {}
    if args.keep:
        if not out.exists():
            print(f"error: --keep: no document at {out} to carry sections over from")
            return 2
        commentary, kept = split_sections(out.read_text())
    sections = {f.relative_to(root).as_posix(): section(f, f.relative_to(root).as_posix()) for f in folders}
    sections.update({f"Benchmarks: {p.name}": bench_section(p) for p in sorted(root.glob("bench*.json"))})
    kept = {name: text for name, text in kept.items() if name not in sections}
    if not sections and not kept:
        print(f"error: no results/<system>/table.md under {root}; run `make eval SYSTEM=...` first")
        return 2
    head = ["# Results", "", "Written by `make report` from the tables under `results/`. Every section names the "
            "command, commit and config that made it; rerun them to reproduce.", "", READING, ""]
    if args.note:
        head += [args.note, ""]
    if (root / "notes.md").exists():  # commentary kept with the results (misses and their reasons)
        head += [(root / "notes.md").read_text().strip(), ""]
    elif commentary:
        head += [commentary, ""]
    every = {**kept, **sections}
    folder_names = sorted(n for n in every if not n.startswith("Benchmarks: "))
    bench_names = sorted(n for n in every if n.startswith("Benchmarks: "))
    table11 = [t for t in (table11_section(root, kept),) if t]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(head + table11 + [every[n] for n in folder_names + bench_names]) + "\n")
    carried = f", {len(kept)} section(s) carried over" if kept else ""
    print(f"[report] {len(folders)} folder(s){carried} -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
