"""Ray for the commands' ``--backend ray``: joining a cluster, and running one function over
many inputs on it with the results handed back as they finish.

Used by ``avsi-eval table1`` (a trial per task), ``avsi-data generate`` (a scene per task) and
``avsi-train sweep`` (a training run per task). Each caller keeps its own bookkeeping (the
journal, the data folder, the run folders) on the machine that runs the command: the tasks
return their results instead of writing to the workers' disks, so a cluster needs no shared
file system, and whatever finished is recorded by the caller before the next result is taken.

A task lost with its worker process or its node (killed, out of memory, the node gone) is run
again elsewhere, up to ``max_retries`` times (Ray's task retries); every task here is a pure
function of its arguments (trials and scenes are drawn from their seeds), so a retried task
returns what the lost one would have. An exception raised *by* a task is not retried: it is
re-raised here with its own type (Ray's ``RayTaskError`` derives from it).

Ray is an optional extra: ``pip install -c constraints.txt -e '.[ray]'``. A worker process
runs many tasks one after another, so the interpreter, torch, MuJoCo and the segmentation
network are loaded once per worker, not once per task. Ray gives each task's process
``OMP_NUM_THREADS`` = its CPUs (1 here), as the local pools do.
"""

from __future__ import annotations

import argparse
import logging
import socket
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

INSTALL_HINT = "pip install -c constraints.txt -e '.[ray]'"
BACKENDS = ("local", "ray")
DEFAULT_MAX_RETRIES = 3
"""Times a task lost with its worker or node is run again (Ray's own default)."""


class RayUnavailable(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached; the message says what to do."""


def import_ray():
    """The ``ray`` module, or :class:`RayUnavailable` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailable(f"--backend ray needs Ray, an optional extra: {INSTALL_HINT} ({exc})") from None
    return ray


def add_backend_arguments(parser: argparse.ArgumentParser, unit: str) -> None:
    """``--backend local|ray`` and ``--address``; ``unit`` names what runs as one task ("trial")."""
    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help=f"local: worker processes on this machine (default); ray: each {unit} a Ray task "
                             f"on a cluster (needs the ray extra: {INSTALL_HINT})")  # fmt: skip
    parser.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                        help="with --backend ray: the cluster's head, as 'ray start --head' printed it, or 'auto' "
                             "for the one started on this machine; without it, a Ray of this run's own is "
                             "started here and stopped at the end")  # fmt: skip


def check_backend_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse ``--address`` without ``--backend ray`` (it would be silently ignored)."""
    if args.address is not None and args.backend != "ray":
        parser.error("--address is for --backend ray")


def _unreachable(address: str | None, exc: BaseException) -> RayUnavailable:
    where = f"the Ray cluster at {address}" if address else "a Ray of this run's own"
    return RayUnavailable(
        f"cannot start or join {where}: {exc}. On the head node run 'ray start --head', on every other node "
        f"'ray start --address HEAD:6379', each with the cluster's token (RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token; "
        f"'ray get-auth-token --generate' makes one), then pass --address HEAD:6379 (docs/cluster.md)"
    )


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Raise :class:`RayUnavailable` at once when nothing listens at ``HOST:PORT`` (``ray.init``
    would retry for minutes, printing a warning every few seconds). ``auto`` is left to Ray."""
    if address == "auto" or address.startswith("ray://"):
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise RayUnavailable(f"--address {address!r} is not HOST:PORT (or auto)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise _unreachable(address, exc) from None


@contextmanager
def ray_session(address: str | None, num_cpus: int | None = None) -> Iterator[Any]:
    """Connect to the cluster at ``address`` (or start a private one with ``num_cpus``) for the block."""
    ray = import_ray()
    kwargs: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
    if address is None:
        kwargs.update(num_cpus=num_cpus, include_dashboard=False)
    else:
        check_reachable(address)
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:  # AuthenticationError is a RuntimeError
        raise _unreachable(address, exc) from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _call(fn: Callable[..., Any], *args: Any) -> Any:
    """The one remote function: ``fn`` travels as an argument, so partials and callables work too
    (``ray.remote`` takes plain functions only)."""
    return fn(*args)


def cluster_cpus(ray: Any) -> int:
    """The CPUs the cluster has now (it may grow or shrink while a run goes on)."""
    return int(ray.cluster_resources().get("CPU", 0))


def run_tasks(
    ray: Any,
    fn: Callable[..., Any],
    arguments: Sequence[tuple],
    *,
    num_cpus: float = 1,
    in_flight: int | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
    on_error: Callable[[int, BaseException], BaseException] | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yield ``(k, fn(*arguments[k]))`` as the tasks finish, in any order.

    ``fn`` must be importable on the workers (a module-level function of an installed
    package, or a partial of one). At most ``in_flight`` tasks are submitted at a time (all
    of them when None: Ray queues them until CPUs are free, and an autoscaler sees the
    demand). A task's exception is raised here, through ``on_error(k, exc)`` when given (to
    say which input failed). Leaving the iterator early, by an exception here or the
    consumer closing it, cancels the tasks not yet finished.
    """
    remote = ray.remote(_call).options(num_cpus=num_cpus, max_retries=max_retries, retry_exceptions=False)
    limit = len(arguments) if in_flight is None else max(1, in_flight)
    pending: dict[Any, int] = {}
    submitted = 0
    try:
        while pending or submitted < len(arguments):
            while submitted < len(arguments) and len(pending) < limit:
                pending[remote.remote(fn, *arguments[submitted])] = submitted
                submitted += 1
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                k = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:
                    raise (on_error(k, exc) if on_error else exc)
                yield k, result
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
