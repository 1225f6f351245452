"""The README's API example runs as written (with a freshly trained tiny model)."""
import re
from pathlib import Path

import numpy as np

from occam_jax import checkpoint

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs(tiny_branin, tmp_path):
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    path = checkpoint.save_model(tmp_path / "model", tiny_branin["model"])
    assert '"results/branin/models/seed_0/model"' in code
    code = code.replace('"results/branin/models/seed_0/model"', repr(str(path)))
    scope = {}
    exec(compile(code, "README.md", "exec"), scope)
    system = tiny_branin["system"]
    assert np.all(system.gains.contains(np.asarray(scope["gains_b"])))
    assert scope["gains_b"].shape == (1024, 2)
