"""Multi-process runs on JAX's multi-controller runtime (``jax.distributed``).

Every process runs the same program; ``jax.devices()`` then lists the devices of all processes
and a jitted function applied to a global array runs on all of them (``occam_jax.sharding``
builds such arrays).  One process per host (or per GPU) is the usual layout; on CPU the
processes talk through gloo collectives (JAX's default CPU collectives).

Configure a run with flags or environment variables (flags win):

    --num-processes N      JAX_NUM_PROCESSES
    --process-id i         JAX_PROCESS_ID          (0 .. N-1; process 0 is the coordinator)
    --coordinator h:p      JAX_COORDINATOR_ADDRESS (host:port of process 0, reachable by all)

``python -m experiments.launch -n N -- <command>`` starts N local processes with these
variables set (a test and debugging aid).  With N unset or 1 nothing is initialised and
every helper here degrades to the one-process case, so library code can call them always.

Output convention: process 0 writes files; the others compute their share and wait at
``barrier`` (see ``occam_jax.dataset``).  ``initialize`` must run before the first JAX
computation of the process.
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--num-processes``, ``--process-id`` and ``--coordinator`` to a CLI parser."""
    g = parser.add_argument_group("multi-process (jax.distributed)")
    g.add_argument("--num-processes", type=int, default=None,
                   help=f"processes in the run (default ${ENV_NUM_PROCESSES} or 1)")
    g.add_argument("--process-id", type=int, default=None,
                   help=f"this process's index 0..N-1 (default ${ENV_PROCESS_ID})")
    g.add_argument("--coordinator", default=None,
                   help=f"host:port of process 0 (default ${ENV_COORDINATOR})")


def settings(num_processes: int | None = None, process_id: int | None = None,
             coordinator: str | None = None) -> tuple[int, int, str | None]:
    """(num_processes, process_id, coordinator) from the arguments, else the environment;
    validated (ValueError naming the flag)."""
    env = os.environ
    n = num_processes if num_processes is not None else int(env.get(ENV_NUM_PROCESSES, "1"))
    i = process_id if process_id is not None else int(env.get(ENV_PROCESS_ID, "0"))
    addr = coordinator if coordinator is not None else env.get(ENV_COORDINATOR)
    if n < 1:
        raise ValueError(f"--num-processes must be >= 1, got {n}")
    if not 0 <= i < n:
        raise ValueError(f"--process-id must be in 0..{n - 1}, got {i}")
    if n > 1 and not addr:
        raise ValueError(f"a {n}-process run needs --coordinator host:port (or ${ENV_COORDINATOR})")
    if addr and (":" not in addr or not addr.rsplit(":", 1)[1].isdigit()):
        raise ValueError(f"--coordinator must be host:port, got {addr!r}")
    return n, i, addr


def initialize(num_processes: int | None = None, process_id: int | None = None,
               coordinator: str | None = None, timeout_s: int = 120) -> bool:
    """Join a multi-process run (``jax.distributed.initialize``); returns True if one was
    joined, False for a one-process run.  Safe to call twice."""
    n, i, addr = settings(num_processes, process_id, coordinator)
    if n == 1:
        return False
    if jax.distributed.is_initialized():
        return True
    jax.distributed.initialize(coordinator_address=addr, num_processes=n, process_id=i,
                               initialization_timeout=timeout_s)
    return True


def initialize_from_args(args: argparse.Namespace) -> bool:
    """``initialize`` from a namespace parsed with ``add_arguments``."""
    return initialize(args.num_processes, args.process_id, args.coordinator)


def process_index() -> int:
    return jax.process_index()


def process_count() -> int:
    return jax.process_count()


def is_main() -> bool:
    """True on the process that writes output files (process 0)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process reaches the barrier of the same ``name`` (no-op alone)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def broadcast(obj):
    """Process 0's JSON-serialisable ``obj``, returned on every process (identity alone)."""
    if jax.process_count() == 1:
        return obj
    from jax.experimental import multihost_utils

    raw = np.frombuffer(json.dumps(obj).encode(), np.uint8) if is_main() else np.zeros(0, np.uint8)
    size = int(multihost_utils.broadcast_one_to_all(np.asarray(raw.size, np.int64)))
    buf = np.zeros(size, np.uint8)
    buf[: raw.size] = raw
    buf = multihost_utils.broadcast_one_to_all(buf)
    return json.loads(bytes(np.asarray(buf)).decode())
