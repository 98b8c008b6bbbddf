"""Ray tasks: ``map_runs`` is ``[fn(item) for item in items]`` with each call a Ray task, or, without Ray, one
after another in this process with the same results. It serves the sweeps' runs (experiment.sweep), the
potential-field search's chunks and the refinement's iLQR batches (``methods.potential_field.ray``,
``solver.refine.ray_tasks``).

Each task declares its CPUs and runs with that many torch threads, so tasks never oversubscribe the cores.
Ray starts a local instance on this machine's cores, or joins a cluster (``address``), and ships this
torchgc package to its workers.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import socket
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TypeVar

import torch

__all__ = ["ray_available", "check_reachable", "init_ray", "map_runs", "config_map"]

Item = TypeVar("Item")
Result = TypeVar("Result")


def ray_available() -> bool:
    """Whether Ray is installed (``pip install -e ".[ray]"``)."""
    return importlib.util.find_spec("ray") is not None


def init_ray(address: str | None = None, num_cpus: int | None = None) -> None:
    """Start a local Ray instance on ``num_cpus`` cores (default: all), or join the cluster at ``address``.

    Ships this process's torchgc package to the workers (Ray's ``py_modules``), so that tasks run the same
    code as the caller; the cluster's nodes need torchgc's dependencies installed. Does nothing when Ray is
    already initialised (a sweep's runs, a test's instance). An ``address`` that is not HOST:PORT,
    ray://HOST:PORT, auto or local raises ValueError; one where nothing answers within seconds (Ray itself
    retries for minutes), or that Ray refuses, ConnectionError.
    """
    if not ray_available():
        raise ModuleNotFoundError('Ray is not installed; pip install -e ".[ray]"')
    import ray

    import torchgc

    if address is not None:
        check_reachable(address)
    if ray.is_initialized():
        return
    # Ray lowers its workers' priority (nice 15), which starves them on a machine that runs other work; the
    # tasks are the work, so a local instance gives them the caller's priority (RAY_worker_niceness overrides).
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(
        address=address,
        num_cpus=num_cpus if address is None else None,
        include_dashboard=False,
        runtime_env={"py_modules": [str(Path(torchgc.__file__).parent)]},
    )


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """ValueError unless ``address`` is a Ray address (HOST:PORT, ray://HOST:PORT, auto, local);
    ConnectionError unless something accepts a TCP connection at its HOST:PORT within ``timeout`` seconds."""
    if address in ("auto", "local"):
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"{address!r} is not HOST:PORT (what `ray start --head` prints), ray://HOST:PORT or auto")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as e:
        raise ConnectionError(
            f"nothing answers at {host}:{port} ({e.strerror or e}); start Ray there (`ray start --head`) and pass "
            "the address it prints"
        ) from None


def _call(fn: Callable[[Item], Result], item: Item, threads: int) -> Result:
    torch.set_num_threads(threads)
    return fn(item)


def map_runs(
    fn: Callable[[Item], Result],
    items: Iterable[Item],
    use_ray: bool | None = None,
    cpus: int | Sequence[int] = 1,
    address: str | None = None,
) -> list[Result]:
    """``[fn(item) for item in items]``, each call a Ray task or, without Ray, one after another here.

    Args:
        fn: a picklable function (module level, or a ``functools.partial`` of one) of one item.
        items: its arguments; picklable.
        use_ray: True requires Ray, False runs in this process, None uses Ray when it is installed. A single
            item always runs in this process: a task would only add Ray's start-up.
        cpus: CPUs each call declares to Ray and the torch threads it runs with (one number, or one per item).
        address: a Ray cluster to join (``ray start --head`` prints it); None starts a local instance.

    Returns the results in the order of ``items``. An exception in ``fn`` propagates as its own type.
    """
    items = list(items)
    threads = [cpus] * len(items) if isinstance(cpus, int) else list(cpus)
    if len(threads) != len(items) or min(threads, default=1) < 1:
        raise ValueError(f"map_runs: cpus must be one positive number or one per item, got {cpus!r}")
    if use_ray and not ray_available():
        raise ModuleNotFoundError('map_runs: use_ray=True but Ray is not installed; pip install -e ".[ray]"')
    if len(items) <= 1 or use_ray is False or not ray_available():
        before = torch.get_num_threads()
        try:
            return [_call(fn, item, n) for item, n in zip(items, threads)]
        finally:
            torch.set_num_threads(before)
    import ray

    init_ray(address)
    task = ray.remote(_call)
    refs = [task.options(num_cpus=n).remote(fn, item, n) for item, n in zip(items, threads)]
    try:
        return ray.get(refs)
    except ray.exceptions.RayTaskError as e:
        raise e.as_instanceof_cause() from None


def config_map(key: str, cpus: int) -> Callable:
    """``map_runs`` as a config key asks for it (``key``: e.g. methods.potential_field.ray): Ray tasks of ``cpus``
    CPUs each, or, with a warning naming the key, one call after another here when Ray is not installed."""
    if not ray_available():
        warnings.warn(
            f'{key}: Ray is not installed (pip install -e ".[ray]"); its tasks run one after another in this process',
            stacklevel=3,
        )
    return functools.partial(map_runs, use_ray=None, cpus=cpus)
