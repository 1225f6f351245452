"""Start N local processes of one multi-process (``jax.distributed``) run.

    python -m experiments.launch -n 2 -- dataset --system branin          # experiments.run args
    python -m experiments.launch -n 2 -- -m experiments.bench --skip-sims  # any module
    python -m experiments.launch -n 2 --devices-per-process 2 -- script.py --flag

Each process gets ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` and ``JAX_COORDINATOR_ADDRESS``
(a free localhost port) and joins the run (``occam_jax.distributed.initialize``) before the
command starts, so any command works unchanged.  A command that does not start with ``-m``,
``-c`` or a ``.py`` path is taken as arguments of ``experiments.run``.  Output lines of
process i > 0 are prefixed with ``[i]``.  If one process fails the others are stopped; the
exit status is the first non-zero one.  ``--cpu`` (the default) runs every process on CPU;
``--devices-per-process K`` gives each K CPU devices.  On several hosts, run the command on
each with ``--num-processes/--process-id/--coordinator`` (see ``occam_jax.distributed``).
"""
from __future__ import annotations

import argparse
import os
import runpy
import socket
import subprocess
import sys
import threading
import time


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def python_args(command: list[str]) -> list[str]:
    """The arguments after ``python`` for a launcher command (see the module docstring)."""
    if not command:
        raise ValueError("no command given after --")
    if command[0] in ("-m", "-c") or command[0].endswith(".py"):
        return command
    return ["-m", "experiments.run", *command]


def _pump(stream, prefix: str, out) -> None:
    for line in iter(stream.readline, ""):
        out.write(prefix + line)
        out.flush()
    stream.close()


def launch(n: int, command: list[str], devices_per_process: int = 1, cpu: bool = True,
           port: int | None = None, timeout_s: float | None = None) -> int:
    """Run ``python <python_args(command)>`` as processes 0..n-1 of one run; returns the exit status."""
    if n < 1:
        raise ValueError(f"-n must be >= 1, got {n}")
    args = python_args(command)
    addr = f"127.0.0.1:{port or free_port()}"
    procs, pumps = [], []
    for i in range(n):
        env = dict(os.environ, JAX_NUM_PROCESSES=str(n), JAX_PROCESS_ID=str(i), JAX_COORDINATOR_ADDRESS=addr)
        if cpu:
            env["JAX_PLATFORMS"] = "cpu"
            flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
            env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices_per_process}"])
        p = subprocess.Popen([sys.executable, "-m", "experiments.launch", "--child", "--", *args], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        t = threading.Thread(target=_pump, args=(p.stdout, "" if i == 0 else f"[{i}] ", sys.stdout), daemon=True)
        t.start()
        procs.append(p)
        pumps.append(t)
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    status = 0
    while any(p.poll() is None for p in procs):
        failed = [p.returncode for p in procs if p.returncode not in (None, 0)]
        late = deadline is not None and time.monotonic() > deadline
        if failed or late:
            status = failed[0] if failed else 124
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            break
        time.sleep(0.05)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    for t in pumps:
        t.join(timeout=5)
    return status or next((p.returncode for p in procs if p.returncode), 0)


def _child(args: list[str]) -> None:
    """Inside one launched process: join the run, then run the command as ``__main__``."""
    from occam_jax import distributed

    distributed.initialize()
    if args[0] == "-m":
        sys.argv = [args[1], *args[2:]]
        runpy.run_module(args[1], run_name="__main__", alter_sys=True)
    elif args[0] == "-c":
        sys.argv = ["-c", *args[2:]]
        exec(compile(args[1], "<launch -c>", "exec"), {"__name__": "__main__"})
    else:
        sys.argv = list(args)
        runpy.run_path(args[0], run_name="__main__")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    head, command = (argv[: argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    ap = argparse.ArgumentParser(prog="python -m experiments.launch", description=__doc__.split("\n\n")[0],
                                 usage="%(prog)s -n N [options] -- COMMAND ...")
    ap.add_argument("-n", "--num-processes", type=int, required="--child" not in head, help="processes to start")
    ap.add_argument("--devices-per-process", type=int, default=1, help="CPU devices of each process (default 1)")
    ap.add_argument("--no-cpu", dest="cpu", action="store_false", help="do not force JAX_PLATFORMS=cpu")
    ap.add_argument("--port", type=int, default=None, help="coordinator port (default: a free one)")
    ap.add_argument("--timeout", type=float, default=None, help="stop every process after this many seconds")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    opts = ap.parse_args(head)
    if not command:
        ap.error("give the command after --, e.g. `-- dataset --system branin`")
    if opts.child:
        _child(command)
        return 0
    return launch(opts.num_processes, command, opts.devices_per_process, opts.cpu, opts.port, opts.timeout)


if __name__ == "__main__":
    raise SystemExit(main())
