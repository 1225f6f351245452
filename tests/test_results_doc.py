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
