"""Where independent tasks run: in this process, in local worker processes, or on a Ray cluster.

Every executor has the same two calls, :meth:`submit` (returns a :class:`concurrent.futures.Future`) and
:meth:`shutdown`, so ``batch``, ``eval`` and ``grasp bench`` are written once against them and their results
do not depend on where the tasks ran. Nothing here schedules: local processes are a
:class:`~concurrent.futures.ProcessPoolExecutor`, the cluster is Ray's.

An *initializer* runs once in each worker before its first task (loading a robot and a checkpoint, say); its
arguments are sent to each worker once, not with every task. Task functions and their arguments must be
picklable (module-level functions).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from typing import Any, Callable

from dextele.errors import InputError, require


def default_jobs() -> int:
    """Worker processes when ``--jobs`` is not given: the CPU cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


class InlineExecutor:
    """Runs each task at once in this process (``--jobs 1``): no start-up cost, same results."""

    workers = 1

    def __init__(self, initializer: Callable | None = None, initargs: tuple = ()):
        if initializer is not None:
            initializer(*initargs)

    def submit(self, fn: Callable, *args) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 (the caller reads it from the future, as with a pool)
            future.set_exception(exc)
        return future

    def shutdown(self) -> None:
        pass


def _worker_start(initializer: Callable | None, initargs: tuple) -> None:
    """First thing in a worker process: no progress bars of its own (the parent draws them), then the
    caller's initializer."""
    from dextele.progress import set_quiet

    set_quiet(True)
    if initializer is not None:
        initializer(*initargs)


class LocalExecutor:
    """``jobs`` worker processes on this machine (started with ``spawn``: no state forked from the parent,
    so torch and MuJoCo start clean)."""

    def __init__(self, jobs: int, initializer: Callable | None = None, initargs: tuple = ()):
        self.workers = jobs
        self._pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_worker_start, initargs=(initializer, initargs))

    def submit(self, fn: Callable, *args) -> cf.Future:
        return self._pool.submit(fn, *args)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


#: per Ray worker process: the ids of the initializers that have already run in it
_ray_initialised: set[str] = set()


def _ray_task(fn: Callable, init: list, *args) -> Any:
    """What a Ray worker runs: the initializer once per process (its arguments fetched from the object
    store only then; ``init`` is a list so that Ray does not fetch them for every task), then ``fn``."""
    import ray

    ref = init[0]
    if ref.hex() not in _ray_initialised:
        _worker_start(*ray.get(ref))
        _ray_initialised.add(ref.hex())
    return fn(*args)


class RayExecutor:
    """Tasks on a Ray cluster (``address``: ``auto`` for a running local cluster or a head's ``HOST:PORT``),
    or on a private local Ray instance of ``num_cpus`` when ``address`` is None.

    A task whose worker dies (killed, out of memory, node lost) is run again, up to ``max_retries`` times;
    an exception the task itself raises is not retried (the same input would fail the same way).
    """

    def __init__(self, address: str | None, initializer: Callable | None = None, initargs: tuple = (),
                 max_retries: int = 3, num_cpus: int | None = None):
        ray = require("ray", "ray")
        self._owned = not ray.is_initialized()
        if self._owned:
            kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if address is None:  # a new instance on this machine only, on the loopback interface
                address = "local"
                # Ray starts its workers at nice 15; a private instance is the user's foreground job, so at the
                # priority of local worker processes (on a shared machine nice 15 loses to everything else)
                kwargs |= {"num_cpus": num_cpus or default_jobs(), "_node_ip_address": "127.0.0.1",
                           "_system_config": {"worker_niceness": 0}}
            try:
                ray.init(address=address, **kwargs)
            except ConnectionError as exc:
                raise InputError(f"--ray: {address!r}: no Ray cluster there ({exc}); expected 'auto' on a node "
                                 f"of a running cluster ('ray start --head') or the head's HOST:PORT") from None
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._init = [ray.put((initializer, initargs))]
        self._remote = ray.remote(max_retries=max_retries, retry_exceptions=False, num_cpus=1)(_ray_task)

    def submit(self, fn: Callable, *args) -> cf.Future:
        return self._remote.remote(fn, self._init, *args).future()

    def shutdown(self) -> None:
        import ray

        if self._owned:
            ray.shutdown()


def make_executor(jobs: int | None = None, ray_address: str | None = None, initializer: Callable | None = None,
                  initargs: tuple = ()):
    """The executor the options ask for: Ray when ``ray_address`` is given (``auto``, ``HOST:PORT``, or
    ``local`` for a private instance of ``jobs`` CPUs), else ``jobs`` local processes (in this process when
    ``jobs`` is 1; None: :func:`default_jobs`)."""
    if ray_address is not None:  # "local": a private Ray instance of `jobs` CPUs on this machine
        local = ray_address == "local"
        return RayExecutor(None if local else ray_address, initializer, initargs, num_cpus=jobs if local else None)
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise InputError(f"--jobs: {jobs}; expected a whole number >= 1")
    if jobs == 1:
        return InlineExecutor(initializer, initargs)
    return LocalExecutor(jobs, initializer, initargs)


def map_ordered(executor, fn: Callable, tasks: list[tuple], on_done: Callable | None = None) -> list:
    """``[fn(*task) for task in tasks]`` on ``executor``, in the order of ``tasks`` whatever order they finish
    in (``on_done(i, result)`` is called as each finishes, e.g. to advance a progress bar)."""
    futures = {executor.submit(fn, *task): i for i, task in enumerate(tasks)}
    results: list = [None] * len(tasks)
    for future in cf.as_completed(futures):
        i = futures[future]
        results[i] = future.result()
        if on_done is not None:
            on_done(i, results[i])
    return results
