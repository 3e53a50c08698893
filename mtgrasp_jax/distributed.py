"""JAX's multi-controller runtime (``jax.distributed``) for the command lines: starting it, and
the few host values the processes of a run exchange.

One process per host (or per GPU) runs the same command; ``start`` connects them before any
JAX computation: ``auto`` as ``jax.distributed.initialize()`` detects SLURM, Open MPI, Cloud
TPU and GKE, or an explicit coordinator address, process count and process id. On CPU the
cross-process collectives are gloo's. A single process (no flag given) never starts it, and
every helper here is then the identity, so single-process runs are unchanged.

Every process must call the exchange helpers (``agree``, ``from_primary``, ``gather_bytes``,
``barrier``) in the same order: they are collectives.
"""

from __future__ import annotations

import json
import socket

import numpy as np


class DistributedError(RuntimeError):
    """The runtime could not be started: the message is the one line a command prints."""


def flag_problem(coordinator: str | None, num_processes: int | None,
                 process_id: int | None) -> str | None:
    """Why the explicit process layout (``--coordinator``, ``--num-processes``,
    ``--process-id``) cannot start the runtime, or None (also None when none is given)."""
    explicit = {"--coordinator": coordinator, "--num-processes": num_processes,
                "--process-id": process_id}
    given = [k for k, v in explicit.items() if v is not None]
    if given and len(given) < 3:
        missing = ", ".join(k for k in explicit if k not in given)
        return f"{', '.join(given)} needs {missing} too (or --distributed alone on a cluster)"
    if not given:
        return None
    host, sep, port = str(coordinator).rpartition(":")
    if not sep or not host or not port.isdigit():
        return f"--coordinator={coordinator}: expected HOST:PORT (e.g. 10.0.0.1:1234)"
    if num_processes < 1:
        return f"--num-processes={num_processes}: expected an integer >= 1"
    if not 0 <= process_id < num_processes:
        return (f"--process-id={process_id}: expected 0 <= id < --num-processes "
                f"({num_processes})")
    return None


def start(auto: bool = False, coordinator: str | None = None, num_processes: int | None = None,
          process_id: int | None = None, timeout_s: int = 300) -> bool:
    """Start ``jax.distributed`` when asked (``auto`` or the three explicit values); returns
    whether it was started. ``DistributedError`` (one line) for bad values, no cluster found,
    or a coordinator that cannot be reached within ``timeout_s``."""
    problem = flag_problem(coordinator, num_processes, process_id)
    if problem:
        raise DistributedError(problem)
    if not auto and coordinator is None:
        return False
    import jax

    # gloo is the default of today's jax; named so that an older default (none) cannot leave
    # CPU processes without cross-process collectives.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=coordinator,
                                   num_processes=num_processes, process_id=process_id,
                                   initialization_timeout=int(timeout_s))
    except ValueError as e:
        if coordinator is None:
            raise DistributedError(
                f"--distributed: no cluster found to take the process layout from ({e}); on "
                "SLURM, Open MPI, Cloud TPU or GKE run inside the job, elsewhere give "
                "--coordinator=HOST:PORT --num-processes=N --process-id=I") from None
        raise DistributedError(f"jax.distributed: {_first_line(e)}") from None
    except Exception as e:   # noqa: BLE001 (the runtime's connection errors have no one type)
        where = coordinator or "the detected coordinator"
        raise DistributedError(f"jax.distributed could not connect to {where} "
                               f"(process {process_id}): {_first_line(e)}") from None
    return True


def free_port() -> int:
    """A TCP port free on this host now (for a coordinator on localhost: tests, one machine)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def is_primary() -> bool:
    """Process 0: the one that writes the run's shared files (config, logs, metrics)."""
    return process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process reaches the barrier ``name``."""
    if process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def gather_bytes(data: bytes) -> list[bytes]:
    """Every process's ``data``, in process order (on every process)."""
    if process_count() == 1:
        return [bytes(data)]
    from jax.experimental import multihost_utils

    size = np.array([len(data)], np.int64)
    sizes = np.asarray(multihost_utils.process_allgather(size)).reshape(-1)
    padded = np.zeros(int(sizes.max()) or 1, np.uint8)
    padded[:len(data)] = np.frombuffer(data, np.uint8)
    rows = np.asarray(multihost_utils.process_allgather(padded)).reshape(len(sizes), -1)
    return [rows[i, :int(n)].tobytes() for i, n in enumerate(sizes)]


def agree(flag: bool) -> bool:
    """True on every process when ``flag`` is true on every process."""
    return all(json.loads(b) for b in gather_bytes(json.dumps(bool(flag)).encode()))


def from_primary(value):
    """Process 0's ``value`` (JSON-serialisable) on every process."""
    if process_count() == 1:
        return value
    return json.loads(gather_bytes(json.dumps(value).encode())[0])


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__
