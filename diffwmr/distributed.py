"""Several processes, one computation: JAX's multi-controller runtime
(``jax.distributed.initialize``) started from command-line flags or the environment.

Every process runs the same command; after :func:`initialize` ``jax.devices()`` lists the
devices of all of them, a study's or an objective's mesh spans them
(:func:`diffwmr.scenarios.scenario_sharding`) and its replicated outputs reach every
process. On CPU the processes exchange data by gloo collectives over TCP. Only process 0
writes files (``jax.process_index() == 0``).

Where each setting comes from, first found: the flag (``--coordinator HOST:PORT
--num-processes N --process-id I``), the environment (``DIFFWMR_COORDINATOR``,
``DIFFWMR_NUM_PROCESSES``, ``DIFFWMR_PROCESS_ID``), or — none of them given, inside a SLURM
step or an Open MPI job of more than one task — JAX's own cluster detection. A process that
dies makes the others fail (JAX's heartbeat, ``--distributed-timeout`` seconds) instead of
waiting for it forever.
"""

from __future__ import annotations

import os

ENVIRONMENT = {
    "coordinator": "DIFFWMR_COORDINATOR",
    "num_processes": "DIFFWMR_NUM_PROCESSES",
    "process_id": "DIFFWMR_PROCESS_ID",
}
TIMEOUT = 60  # s: default initialization and heartbeat timeout


def add_flags(parser):
    """Add ``--coordinator``, ``--num-processes``, ``--process-id`` and
    ``--distributed-timeout`` to an argparse ``parser``."""
    group = parser.add_argument_group("several processes (jax.distributed)")
    group.add_argument("--coordinator", metavar="HOST:PORT",
                       help="address of process 0's coordinator (env DIFFWMR_COORDINATOR)")
    group.add_argument("--num-processes", type=int, metavar="N",
                       help="number of processes (env DIFFWMR_NUM_PROCESSES)")
    group.add_argument("--process-id", type=int, metavar="I",
                       help="this process's rank, 0 … N−1 (env DIFFWMR_PROCESS_ID)")
    group.add_argument("--distributed-timeout", type=int, default=TIMEOUT, metavar="S",
                       help="seconds to wait for the other processes to join, and after "
                       f"which a silent one counts as dead (default {TIMEOUT})")


def settings(args, environ=None):
    """``(coordinator, num_processes, process_id)`` from ``args`` or the environment;
    ``None`` when neither gives any. ValueError naming a missing or wrong one."""
    environ = os.environ if environ is None else environ
    found = {}
    for name, variable in ENVIRONMENT.items():
        value = getattr(args, name, None)
        if value is None and environ.get(variable, "") != "":
            value = environ[variable]
            if name != "coordinator":
                try:
                    value = int(value)
                except ValueError:
                    raise ValueError(f"{variable} must be an integer, got {value!r}") from None
        found[name] = value
    if all(v is None for v in found.values()):
        return None
    missing = [f"--{k.replace('_', '-')}" for k, v in found.items() if v is None]
    if missing:
        raise ValueError(f"several processes need {', '.join(missing)} too (or "
                         f"{', '.join(ENVIRONMENT[k] for k, v in found.items() if v is None)})")
    host, _, port = str(found["coordinator"]).rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--coordinator must be HOST:PORT, got {found['coordinator']!r}")
    n, rank = found["num_processes"], found["process_id"]
    if not 1 <= n <= 65536:
        raise ValueError(f"--num-processes must be in [1, 65536], got {n}")
    if not 0 <= rank < n:
        raise ValueError(f"--process-id must be in [0, {n - 1}], got {rank}")
    return found["coordinator"], n, rank


def _in_cluster(environ):
    """Whether JAX's cluster detection has more than one task to find (SLURM, Open MPI)."""
    for variable in ("SLURM_STEP_NUM_TASKS", "OMPI_COMM_WORLD_SIZE"):
        if environ.get(variable, "").isdigit() and int(environ[variable]) > 1:
            return True
    return False


def initialize(args, environ=None):
    """Join the processes of this run (see the module docstring), before any JAX
    computation; nothing for a single process. Returns the number of processes."""
    import jax

    environ = os.environ if environ is None else environ
    found = settings(args, environ)
    timeout = getattr(args, "distributed_timeout", TIMEOUT)
    if not isinstance(timeout, int) or timeout < 1:
        raise ValueError(f"--distributed-timeout must be a whole number of seconds ≥ 1, got "
                         f"{timeout!r}")
    if found is None and not _in_cluster(environ):
        return 1
    if found is not None and found[1] == 1:
        return 1
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    coordinator, n, rank = found if found is not None else (None, None, None)
    jax.distributed.initialize(
        coordinator, n, rank,
        initialization_timeout=timeout,
        heartbeat_timeout_seconds=timeout,
        shutdown_timeout_seconds=timeout,
    )
    return jax.process_count()
