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
waiting for it forever. With an explicit coordinator, a :func:`handshake` first checks what
JAX would abort on (an unresolvable host, no coordinator, a missing process, a duplicate id)
and says it in one line.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time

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
    from diffwmr.validation import check_range  # (jax is imported, not started)

    check_range("--num-processes", n, 1, 65536)
    check_range("--process-id", rank, 0, n - 1)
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
    coordinator, n, rank = found if found is not None else (None, None, None)
    if found is not None:  # what XLA would abort on (SIGABRT), said in one line instead
        handshake(coordinator, n, rank, timeout)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator, n, rank,
        initialization_timeout=timeout,
        heartbeat_timeout_seconds=timeout,
        shutdown_timeout_seconds=timeout,
    )
    return jax.process_count()


_HELLO = "diffwmr-join"


def handshake(coordinator, n, rank, timeout):
    """Check that the ``n`` processes can join at ``coordinator`` (``HOST:PORT``) before JAX
    joins them: JAX's runtime aborts the process (SIGABRT and a C++ trace) when the host does
    not resolve, no coordinator listens, a process is missing or two claim one id.

    Process 0 listens on the coordinator's port, and every other process connects to it
    (retrying until ``timeout`` s) and sends its id and ``n``; process 0 waits for all of
    them, then answers each "ok" — or the failure, which every process then raises — and
    closes the port for JAX's coordinator (the others close their side first, so that the
    port is left free).

    Raises:
        ValueError: one line naming the address and what failed: the host that does not
            resolve, the port in use (another process 0), no coordinator within ``timeout``,
            how many of the ``n`` processes joined and which ids are missing, the id that
            two processes claimed, or a different ``--num-processes``.
    """
    host, _, port = coordinator.rpartition(":")
    host, port = host.strip("[]"), int(port)
    try:
        address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except (socket.gaierror, UnicodeError) as err:
        raise ValueError(
            f"cannot resolve the coordinator host {host!r} of --coordinator {coordinator} "
            f"({getattr(err, 'strerror', None) or err})"
        ) from None
    if rank == 0:
        _serve(address, coordinator, port, n, timeout)
    else:
        _join(address, coordinator, n, rank, timeout)


def _serve(address, coordinator, port, n, timeout):
    """Process 0's side of :func:`handshake`."""
    family = address[0]
    server = socket.socket(family, socket.SOCK_STREAM)
    try:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", port))
        except OSError as err:
            raise ValueError(
                f"the coordinator port of {coordinator} is in use on this host: another "
                f"process 0 (--process-id 0) is running, or another program holds port {port} "
                f"({err.strerror})"
            ) from None
        server.listen(min(n, 4096))
        joined, failure = {}, None
        deadline = time.monotonic() + timeout
        while len(joined) < n - 1 and failure is None:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            server.settimeout(left)
            try:
                conn, _ = server.accept()
            except TimeoutError:
                break
            claim = _hello(conn, left)
            if claim is None:  # not one of ours (a port scan, a stray client)
                conn.close()
                continue
            their_n, rank = claim
            if their_n != n:
                failure = (f"process {rank} was started with --num-processes {their_n}, process "
                           f"0 with {n} (at {coordinator})")
            elif rank in joined or not 0 < rank < n:
                failure = (f"process id {rank} joined twice at {coordinator}" if rank in joined
                           else f"process id {rank} is not in [1, {n - 1}] (at {coordinator})")
                failure += f"; give every process its own --process-id in [0, {n - 1}]"
            joined.setdefault(rank, []).append(conn)
        if failure is None and len(joined) < n - 1:
            missing = sorted(set(range(1, n)) - set(joined))
            shown = f"{missing[:10]}"[:-1] + (", …]" if len(missing) > 10 else "]")
            failure = (f"{len(joined) + 1} of {n} processes joined {coordinator} within "
                       f"{timeout} s; missing ids {shown}")
        conns = [c for group in joined.values() for c in group]
        for conn in conns:
            with contextlib.suppress(OSError):
                conn.sendall(("ok\n" if failure is None else f"fail {failure}\n").encode())
        for conn in conns:  # the other side closes first: no TIME_WAIT on the port here
            with contextlib.suppress(OSError):
                conn.settimeout(2)
                conn.recv(1)
            conn.close()
    finally:
        server.close()
    if failure is not None:
        raise ValueError(failure)


def _hello(conn, timeout):
    """``(n, rank)`` of a joining process's greeting, or ``None`` for anything else."""
    try:
        conn.settimeout(min(timeout, 5))
        words = _line(conn).split()
        if len(words) == 3 and words[0] == _HELLO:
            return int(words[1]), int(words[2])
    except (OSError, ValueError):
        pass
    return None


def _line(conn, limit=4096):
    data = b""
    while not data.endswith(b"\n") and len(data) < limit:
        part = conn.recv(limit - len(data))
        if not part:
            break
        data += part
    return data.decode(errors="replace").strip()


def _join(address, coordinator, n, rank, timeout):
    """A process ``rank > 0``'s side of :func:`handshake`."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            left = max(deadline - time.monotonic(), 0.1)
            conn = socket.create_connection(address[4][:2], timeout=left)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise ValueError(
                    f"no coordinator answered at {coordinator} within {timeout} s (this is "
                    f"process {rank} of {n}): is process 0 running, at this address and port?"
                ) from None
            time.sleep(0.2)
    with conn:
        try:
            conn.sendall(f"{_HELLO} {n} {rank}\n".encode())
            conn.settimeout(2 * timeout + 5)  # process 0 waits up to its timeout for the others
            answer = _line(conn)
        except OSError as err:
            raise ValueError(
                f"process 0 at {coordinator} did not answer process {rank} ({err})"
            ) from None
    if answer == "ok":
        return
    if answer.startswith("fail "):
        raise ValueError(f"{answer[5:]} (process {rank}: process 0 refused the start)")
    raise ValueError(
        f"process 0 at {coordinator} did not answer process {rank} as a diffwmr run does: "
        "is another program or run using this port?"
    )
