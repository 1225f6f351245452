"""The five systems behind one registry.

Each system lives in its own module (``sims/<name>.py`` or package ``sims/<name>/``) that
defines ``make_system(**options) -> occam_jax.system.System``.  Modules are imported lazily
so that using Branin never imports MuJoCo.  ``get_system`` attaches the system's fixed
reporting normaliser from ``normalisers.json`` (see ``occam_jax.normaliser``).
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import json
from pathlib import Path

NORMALISERS = Path(__file__).with_name("normalisers.json")

SYSTEMS = {
    "branin": "sims.benchmarks:make_branin",
    "hartmann": "sims.benchmarks:make_hartmann",
    "racecar": "sims.racecar:make_system",
    "quadrotor": "sims.quadrotor:make_system",
    "quadruped": "sims.quadruped:make_system",
}


def get_system(name: str, **options):
    """Build the system called ``name`` (one of ``SYSTEMS``) with its options."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; choose one of {sorted(SYSTEMS)}")
    module, attr = SYSTEMS[name].split(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except ImportError as err:  # a system whose module is not there yet or misses a dependency
        raise ValueError(f"system {name!r} is not available: {err}") from err
    system = factory(**options)
    entry = reporting_normalisers().get(name)
    if entry is not None and system.normaliser is None:
        system = dataclasses.replace(system, normaliser=(tuple(entry["mean"]), tuple(entry["std"])))
    return system


@functools.cache
def reporting_normalisers() -> dict:
    """name -> {"mean": [...], "std": [...], "recipe": {...}} from ``sims/normalisers.json``."""
    return json.loads(NORMALISERS.read_text()) if NORMALISERS.exists() else {}
