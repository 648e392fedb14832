"""Where extraction and matching compute: in this process (default), or on a Dask or Ray cluster.

Workers compute shards (a few images, or a run of pairs) and send the arrays back; the stage's
own process stays the only writer of features.h5 / matches.h5 and writes the results in the
order a local run would, so the crash-safety and resume scheme of ``features.h5io`` is
unchanged and the file is byte-identical to a local run (on the CPU both run PyTorch on one
thread per item, the in-process default being ``ThreadExecutor``). A shard lost with a killed
worker is recomputed by the engine (Dask reschedules the tasks of a dead worker, Ray retries
them). A remote cluster must see the image folder and
features.h5 under the same paths (a shared file system).

The executor knows nothing of features or matching: a stage hands it the stage's own shard
function (``features.extract.extract_shard``, ``matching.match.match_shard``, module-level so
the engines pickle them by name), which builds its model once per worker with
``worker_cached``.

Both engines are in the ``[distributed]`` extra and tested. Of the two, Ray is the one we
recommend: on the 2,000-photo simulated survey with two local workers it extracted in 110-135 s
and matched in 42-44 s, Dask in 147-155 s and 51-54 s, with about 15 % less CPU than Dask
(in-process on the same two cores: 120-158 s and 52-54 s; docs/results.md, "Executor"). Dask
starts faster (0.6 s against 2.3 s) and is the smaller install.
"""

from __future__ import annotations

import argparse
import logging
from collections import deque
from itertools import islice
from typing import Any, Callable, Iterable, Iterator

from ..errors import UserError

logger = logging.getLogger(__name__)

ENGINES = ("local", "dask", "ray")
INSTALL_HINT = "pip install 'drkf-sfm[distributed]'"


class Executor:
    """In-process execution: ``submit`` defers the call, ``gather`` runs it."""

    name = "local"
    workers = 1

    def submit(self, fn: Callable, *args: Any) -> Any:
        return fn, args

    def gather(self, handle: Any) -> Any:
        fn, args = handle
        return fn(*args)

    def close(self) -> None:
        pass

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ThreadExecutor(Executor):
    """In-process, ``workers`` items at once, each on one PyTorch thread (the stages' default
    on the CPU).

    PyTorch's intra-op threads wait for each other at every operation, so one item on all
    cores slows down several times over as soon as another process takes a core; independent
    items on one thread each just share what is free, and on an idle machine they are as fast
    or faster (docs/results.md, "Pipeline measurements"). PyTorch's thread count is set to 1
    while the executor is open and restored on ``close``.
    """

    name = "local"

    def __init__(self, workers: int):
        import torch
        from concurrent.futures import ThreadPoolExecutor

        if workers < 1:
            raise UserError(f"workers must be at least 1, not {workers}")
        self.workers, self._torch = workers, torch
        self._threads = torch.get_num_threads()
        torch.set_num_threads(1)
        self.pool = ThreadPoolExecutor(workers, thread_name_prefix="drkf-worker")

    def submit(self, fn: Callable, *args: Any) -> Any:
        return self.pool.submit(fn, *args)

    def gather(self, handle: Any) -> Any:
        return handle.result()

    def close(self) -> None:
        # an error or Ctrl-C: drop the queued items, let the running ones end
        self.pool.shutdown(wait=False, cancel_futures=True)
        self._torch.set_num_threads(self._threads)


def cpu_count() -> int:
    """CPU cores this process may use."""
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def local_executor(workers: int | None, thread_safe: bool, device: Any) -> Executor:
    """The in-process executor of a stage. On the CPU, a ``thread_safe`` component runs on
    ``workers`` threads (default: one per core) of one PyTorch thread each, so its output
    does not depend on the machine's core count; otherwise (a GPU, or a component that is not
    thread-safe) one item at a time, as PyTorch is set up."""
    if workers is not None and workers < 1:
        raise UserError(f"workers must be at least 1, not {workers}")
    if not thread_safe or getattr(device, "type", device) != "cpu":
        return Executor()
    return ThreadExecutor(cpu_count() if workers is None else workers)


class DaskExecutor(Executor):
    """A Dask ``Client``: to ``address``, or to a new local cluster of ``workers`` processes."""

    name = "dask"

    def __init__(self, address: str | None = None, workers: int = 2):
        try:
            import dask
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise UserError(f"--executor dask needs Dask: {INSTALL_HINT}") from None
        # a loaded machine can take a minute to start a worker process: no spurious timeouts
        dask.config.set({"distributed.comm.timeouts.connect": "300s",
                         "distributed.comm.timeouts.tcp": "300s",
                         "distributed.deploy.lost-worker-timeout": "60s"})
        self.cluster = None
        if address:
            try:
                self.client = Client(address, timeout="120s")
            except (OSError, TimeoutError) as e:
                raise UserError(f"cannot reach the Dask scheduler at {address}: {e}") from None
        else:
            self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
        self.workers = max(1, len(self.client.scheduler_info().get("workers", {})) or workers)

    def submit(self, fn: Callable, *args: Any) -> Any:
        # pure=False: every shard is its own task, never deduplicated by Dask
        return self.client.submit(fn, *args, pure=False, retries=2)

    def gather(self, handle: Any) -> Any:
        return handle.result()

    def worker_pids(self) -> dict[str, int]:
        import os

        return self.client.run(os.getpid)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


class RayExecutor(Executor):
    """Ray tasks: on the cluster at ``address``, or on a new local one of ``workers`` CPUs."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int = 2):
        try:
            import ray
        except ImportError:
            raise UserError(f"--executor ray needs Ray: {INSTALL_HINT}") from None
        self.ray, self.owned = ray, not ray.is_initialized()
        if self.owned:
            ray.init(address=address, num_cpus=None if address else workers,
                     include_dashboard=False, log_to_driver=False)
        self.workers = max(1, int(ray.cluster_resources().get("CPU", workers)))
        self._remote: dict[Callable, Any] = {}

    def submit(self, fn: Callable, *args: Any) -> Any:
        if fn not in self._remote:  # max_retries: a task lost with its worker runs again
            self._remote[fn] = self.ray.remote(max_retries=3)(fn)
        return self._remote[fn].remote(*args)

    def gather(self, handle: Any) -> Any:
        return self.ray.get(handle)

    def worker_pids(self) -> dict[str, int]:
        """The task workers of a local cluster this executor started: children of its raylet
        (a child of this process) named ``ray::IDLE`` or ``ray::<task>``, not its agents."""
        import psutil  # a dependency of Ray

        return {f"{p.name()}-{p.pid}": p.pid for raylet in psutil.Process().children(recursive=True)
                if raylet.name() == "raylet" for p in raylet.children()
                if p.name().startswith("ray::") and not p.name().endswith("Agent")}

    def close(self) -> None:
        if self.owned:
            self.ray.shutdown()


def get_executor(name: str = "local", cluster: str | None = None, workers: int = 2) -> Executor:
    """The executor ``name`` (``ENGINES``); ``cluster``: the scheduler / head address (default:
    start a local cluster of ``workers`` processes)."""
    if name not in ENGINES:
        raise UserError(f"--executor must be one of {', '.join(ENGINES)}, not {name!r}")
    if name == "local":
        if cluster:
            raise UserError("--cluster needs --executor dask or ray")
        return Executor()
    return (DaskExecutor if name == "dask" else RayExecutor)(cluster, workers)


def ordered(executor: Executor, fn: Callable, shards: Iterable[Any], *args: Any,
            window: int | None = None) -> Iterator[Any]:
    """Yield the items of ``fn(shard, *args)`` (a list each) shard by shard, in order.

    At most ``window`` shards are in flight (default 2 per worker), which bounds the results
    held in memory while an early shard is still computing.
    """
    window = window or 2 * executor.workers
    it = iter(shards)
    pending = deque(executor.submit(fn, s, *args) for s in islice(it, window))
    while pending:
        result = executor.gather(pending.popleft())
        for s in islice(it, 1):
            pending.append(executor.submit(fn, s, *args))
        yield from result


def shards(items: list, size: int) -> Iterator[list]:
    for i in range(0, len(items), size):
        yield items[i:i + size]


# What a worker process keeps between the shards it runs (one model at a time): the stage
# modules hand the engines their own shard functions, which build their model through this.
_worker_cache: dict[str, Any] = {}


def worker_cached(key: str, build: Callable[[], Any]) -> Any:
    """``build()`` once per worker process and ``key`` (a new key drops the old object)."""
    if key not in _worker_cache:
        _worker_cache.clear()
        _worker_cache[key] = build()
    return _worker_cache[key]


def one_torch_thread(on_cpu: bool) -> None:
    """As the in-process ``ThreadExecutor``: one PyTorch thread per task on the CPU, so a
    worker computes the bits a local run does (and workers do not oversubscribe the cores)."""
    if on_cpu:
        import torch

        torch.set_num_threads(1)


def add_arguments(parser: argparse.ArgumentParser, workers: bool = True) -> None:
    """``--executor``, ``--cluster`` (and ``--workers``) for a sub-command."""
    parser.add_argument("--executor", choices=ENGINES, default="local",
                        help="where to compute: this process (default), or a Dask / Ray "
                             f"cluster ({INSTALL_HINT})")
    parser.add_argument("--cluster", default=None, metavar="ADDRESS",
                        help="scheduler (Dask) or head (Ray) address; default: start a local "
                             "cluster of 2 worker processes")
    if not workers:
        return
    parser.add_argument("--workers", type=int, default=2,
                        help="processes of a local cluster (default %(default)s)")
