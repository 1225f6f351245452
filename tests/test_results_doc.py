"""`make report`'s benchmark section: every target with a result, marked met exactly when the value is below it."""
import json

from experiments import results_doc


def test_bench_section_marks_each_target(tmp_path):
    info = dict(machine="x86_64 cores=2", commit="abc1234", backend="gpu", device_kind="NVIDIA H100", device_count=1,
                jax="0.10.2")
    results = {"a.s": 0.4, "b.s": 0.6, "c.s": 1.0, "load_average_at_start": "0.50", "load_average_at_end": "0.70"}
    targets = {"a.s": 0.5, "b.s": 0.5, "missing.s": 1.0, "c.s": 1.0}
    path = tmp_path / "bench_gpu.json"
    path.write_text(json.dumps(dict(info=info, results=results, targets=targets, errors={"sims": "ValueError: x"})))
    text = results_doc.bench_section(path)
    rows = {line.split("|")[1].strip(): line.split("|")[4].strip() for line in text.splitlines()
            if line.startswith("| `")}
    assert rows == {"`a.s`": "yes", "`b.s`": "**no**", "`c.s`": "**no**"}  # equal to the target is not below it
    assert "NVIDIA H100 x 1" in text and "abc1234" in text and "`sims` (ValueError: x)" in text


def test_timings_table_gives_each_run_its_minutes_per_stage():
    runs = [dict(command="paper", commit="abc", stages={"dataset": 120.0, "train": 60.0}, total_s=180.0),
            dict(command="paper", commit="def", stages={"dataset": 3.0, "eval": 600.0}, total_s=603.0)]
    rows = [line.split("|")[1:-1] for line in results_doc.timings_table(runs).splitlines() if line.startswith("| ")]
    head, first, second = ([c.strip() for c in r] for r in rows)
    assert head[3:] == ["dataset", "train", "eval", "total"]
    assert first[3:] == ["2.0", "1.0", "-", "3.0"] and second[3:] == ["0.1", "-", "10.0", "10.1"]


def test_table11_puts_the_papers_row_beside_ours_for_each_robot_found(tmp_path):
    head = "method,\"final reward (last 5, crash = 0)\",between training seeds,crash %\n"
    for robot, rows in (("racecar", "OCCAM,1.0 ± 0.5,1.0 ± 0.1,7.0\nNominal,0.8 ± 0.4,-,6.0\n"),
                        ("quadrotor", "L1-adaptive,1.4 ± 0.6,-,50.0\nOCCAM (paper),0.9 ± 0.3,0.9 ± 0.2,20.0\n")):
        (tmp_path / f"{robot}_paper").mkdir()
        (tmp_path / f"{robot}_paper" / "table.csv").write_text(head + rows)
    text = results_doc.table11_section(tmp_path)
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in text.splitlines() if line.startswith("| ") and not line.startswith("| method")}
    assert "quadruped" not in text  # no folder, no columns
    assert rows["OCCAM"] == ["1.0 ± 0.5 (1.0 ± 0.1)", "7.0", "0.44 ± 0.19, 4 %", "-", "-", "1.82 ± 0.40, 37.5 %"]
    assert rows["L1-adaptive"] == ["-", "-", "-", "1.4 ± 0.6 (-)", "50.0", "1.37 ± 0.55, 57.5 %"]
    assert rows["OCCAM (paper)"][:3] == ["-", "-", "-"] and rows["OCCAM (paper)"][5] == "-"
    assert rows["LK-GP"][2] == "0.49 ± 0.08, 0 %"  # a paper row that we did not run still shows the paper's
    assert results_doc.table11_section(tmp_path / "nothing") == ""


def test_report_gives_a_folders_other_test_set_its_own_section(tmp_path):
    for sub, title in (("racecar_paper", "in_distribution"), ("racecar_paper/ood", "ood"), ("smoke/branin", "x")):
        (tmp_path / sub).mkdir(parents=True)
        (tmp_path / sub / "table.md").write_text(f"### racecar: {title} test set\n")
    out = tmp_path / "results.md"
    assert results_doc.main(["--results", str(tmp_path), "--out", str(out)]) == 0
    text = out.read_text()
    first, second = text.index("## racecar_paper\n"), text.index("## racecar_paper/ood\n")
    assert first < text.index("in_distribution test set") < second < text.index("ood test set")
    assert "smoke" not in text  # a folder of systems (make smoke's) is not a system's test set


def test_keep_replaces_the_rerun_folders_sections_and_carries_the_others_over(tmp_path):
    """A rerun of one robot updates its section and its Table 11 columns; another robot's section, its
    Table 11 columns (read back from its markdown table), the benchmark section and the commentary stay."""
    head = "| method | final reward (last 5, crash = 0) | between training seeds | crash % |\n|---|---|---|---|\n"
    old = tmp_path / "old"
    for robot, row in (("racecar", "| OCCAM | 1.0 ± 0.5 | 1.0 ± 0.1 | 23.5 |\n"),
                       ("quadrotor", "| OCCAM | 16.6 ± 2.5 | 16.6 ± 0.6 | 0.9 |\n")):
        (old / f"{robot}_paper").mkdir(parents=True)
        (old / f"{robot}_paper" / "table.md").write_text(f"### {robot}: in_distribution test set\n\n" + head + row)
    (old / "notes.md").write_text("### Why the misses\n\nThe reasons.")
    (old / "bench.json").write_text(json.dumps(dict(info=dict(machine="m", backend="cpu", device_kind="cpu",
                                                              device_count=1, jax="0"), results={"a.s": 1.0},
                                                    targets={"a.s": 2.0})))
    doc = tmp_path / "results.md"
    assert results_doc.main(["--results", str(old), "--out", str(doc)]) == 0
    new = tmp_path / "new"
    (new / "racecar_paper").mkdir(parents=True)
    (new / "racecar_paper" / "table.md").write_text("### racecar: in_distribution test set\n\n" + head
                                                    + "| OCCAM | 1.2 ± 0.4 | 1.2 ± 0.1 | 4.0 |\n")
    (new / "racecar_paper" / "table.csv").write_text(
        "method,\"final reward (last 5, crash = 0)\",between training seeds,crash %\nOCCAM,1.2 ± 0.4,1.2 ± 0.1,4.0\n")
    assert results_doc.main(["--results", str(new), "--out", str(doc), "--keep"]) == 0
    text = doc.read_text()
    assert "23.5" not in text and "| OCCAM | 1.2 ± 0.4 | 1.2 ± 0.1 | 4.0 |" in text
    assert "| OCCAM | 16.6 ± 2.5 | 16.6 ± 0.6 | 0.9 |" in text and "The reasons." in text and "`a.s`" in text
    table11 = text.split("## Table 11")[1].split("\n## ")[0]
    occam = next(line for line in table11.splitlines() if line.startswith("| OCCAM |"))
    assert [c.strip() for c in occam.split("|")[2:-1]][:5] == [
        "1.2 ± 0.4 (1.2 ± 0.1)", "4.0", "0.44 ± 0.19, 4 %", "16.6 ± 2.5 (16.6 ± 0.6)", "0.9"]
    assert text.count("## racecar_paper\n") == 1 and text.index("## quadrotor_paper") < text.index("## racecar_paper")
    # the same call again changes nothing: carrying over is a fixed point
    assert results_doc.main(["--results", str(new), "--out", str(doc), "--keep"]) == 0
    assert doc.read_text() == text
    assert results_doc.main(["--results", str(new), "--out", str(tmp_path / "none.md"), "--keep"]) == 2
